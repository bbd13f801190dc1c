"""The contract between server and viewers: the wire format (``flatcloud.proto``, ``messages``), the
session state tables (``session``), the atlas and delta layouts (``atlas``, ``delta``) and the limits
(``limits``); ``README.md`` describes it for a viewer in any language.

Nothing here does I/O; both ``flatcloud.server`` and ``flatcloud.client`` import it.
"""
