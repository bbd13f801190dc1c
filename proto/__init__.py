"""The contract between server and viewers: data layouts and (later) the wire format.

Nothing here does I/O; both ``flatcloud.server`` and ``flatcloud.client`` import it.
"""
