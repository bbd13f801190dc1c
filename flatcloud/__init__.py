"""flatcloud: one evolving cloud-weather state, shared by many viewers.

Sub-packages mirror the repository's top level: ``flatcloud.server`` simulates
and encodes, ``flatcloud.client`` decodes and draws, ``flatcloud.proto`` is the
contract between them and ``flatcloud.kernels`` holds device code only.
"""

__version__ = "0.1.0"
