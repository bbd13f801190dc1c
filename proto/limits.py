"""Limits, named once and enforced at the boundaries that read outside input.

Tests feed inputs just over each of these.  Raising one is a deliberate change:
memory on the server and on every viewer scales with them.
"""

#: Largest grid a scene may ask for, in cells (512³ ≈ 134 M cells: the bit-planes
#: take 50 MB, the smoothing sums 0.5 GB).
MAX_GRID_CELLS = 512**3
#: Longest side of the grid, in cells.
MAX_GRID_SIDE = 4096
#: Largest scene file read, in bytes.
MAX_SCENE_BYTES = 1 << 20
#: Most ellipsoids a scene may place.
MAX_ELLIPSOIDS = 256
#: Smoothing window bounds (spatial radius in cells, temporal window in ticks).
MAX_SMOOTHING_RADIUS = 8
MAX_SMOOTHING_FRAMES = 16
#: Most ticks one snapshot's smoothing may be spread over.
MAX_SMOOTHING_SPREAD = 16
#: Fastest tick rate a scene may ask for.
MAX_TICK_HZ = 1000.0

#: Largest atlas in bytes (a 16-bit atlas of the largest grid, unused tiles included, with margin).
MAX_ATLAS_BYTES = 2 * MAX_GRID_CELLS + (64 << 20)
#: Largest frame a viewer accepts: a keyframe of the largest atlas, zstd's worst case included.
MAX_FRAME_BYTES = MAX_ATLAS_BYTES + (MAX_ATLAS_BYTES >> 7) + (1 << 16)
#: Largest frame the server accepts from a viewer (hello, pings, keyframe requests, weather changes).
MAX_CLIENT_FRAME_BYTES = 8192
#: Hello fields.
MAX_TOKEN_BYTES = 256
MAX_VIEWER_NAME_BYTES = 64
#: Largest weather change (JSON) a WeatherChange may carry.
MAX_CHANGE_BYTES = 4096

# -- the daemon's connection limits (server/service.py enforces them) --------------
#: Seconds a new connection has to send its Hello.
HANDSHAKE_TIMEOUT_S = 5.0
#: Viewers served at once.
MAX_VIEWERS = 256
#: WebSocket keep-alive.
PING_INTERVAL_S = 10.0
PING_TIMEOUT_S = 20.0
#: Bytes queued in a viewer's socket before a send waits (the per-viewer memory bound, with one frame).
WRITE_LIMIT_BYTES = 256 << 10
#: Seconds a closing handshake may take before the socket is dropped (peers that never answer).
CLOSE_TIMEOUT_S = 2.0
#: Connections at once from one IP address.
MAX_PER_IP = 16
#: Seconds stop() gives senders to deliver the shutdown notice.
SHUTDOWN_GRACE_S = 1.0
