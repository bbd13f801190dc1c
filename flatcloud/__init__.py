"""flatcloud: one evolving cloud-weather state, shared by many viewers.

Sub-packages mirror the repository's top level: ``flatcloud.server`` simulates,
encodes, serves and fans out, ``flatcloud.client`` decodes and draws,
``flatcloud.proto`` is the contract between them and ``flatcloud.kernels`` holds
device code only.  ``flatcloud.core`` is the foundation they stand on;
``flatcloud.commands`` and ``flatcloud.bench`` are the tools on top.
"""

__version__ = "0.1.0"
