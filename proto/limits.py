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
#: Smoothing weights (window total times spread) stay below this: the sums are 32-bit.
MAX_SMOOTHING_WEIGHT = 2**32
#: Fastest tick rate a scene may ask for.
MAX_TICK_HZ = 1000.0

#: Largest atlas in bytes (a 16-bit atlas of the largest grid, unused tiles included, with margin).
MAX_ATLAS_BYTES = 2 * MAX_GRID_CELLS + (64 << 20)
#: Bytes a frame may carry besides its zstd payload: protobuf framing, hashes and a
#: delta's tile list (up to MAX_GRID_SIDE indices of two or three bytes each).
FRAME_OVERHEAD_BYTES = 1 << 16


def max_frame_bytes(atlas_bytes: int) -> int:
    """Largest frame that brings an atlas of ``atlas_bytes`` raw bytes up to date.

    A keyframe's worst case: zstd never grows its input by more than 1/128
    (its bound is 1/256 plus a few hundred bytes), plus the frame's overhead.
    """
    return atlas_bytes + (atlas_bytes >> 7) + FRAME_OVERHEAD_BYTES


#: Largest frame a viewer accepts before it knows the atlas: a keyframe of the largest atlas.
MAX_FRAME_BYTES = max_frame_bytes(MAX_ATLAS_BYTES)
#: Largest frame the server accepts from a viewer (hello, pings, keyframe requests, weather changes).
MAX_CLIENT_FRAME_BYTES = 8192
#: Hello fields.
MAX_TOKEN_BYTES = 256
MAX_VIEWER_NAME_BYTES = 64
#: Largest weather change (JSON) a WeatherChange may carry.
MAX_CHANGE_BYTES = 4096
#: zstd levels the server may compress with (negative: zstd's fast modes).
MIN_ZSTD_LEVEL, MAX_ZSTD_LEVEL = -7, 22


def check_zstd_level(level: int) -> int:
    """``level`` if zstd may use it; ValueError naming the range otherwise."""
    if not MIN_ZSTD_LEVEL <= level <= MAX_ZSTD_LEVEL:
        raise ValueError(f"zstd level must be in {MIN_ZSTD_LEVEL}..{MAX_ZSTD_LEVEL}, got {level}")
    return level

# -- connection limits (server/serve/service.py enforces them; viewers use the same keep-alive) --
#: Seconds a new connection has to send its Hello.
HANDSHAKE_TIMEOUT_S = 5.0
#: Viewers served at once.
MAX_VIEWERS = 256
#: WebSocket keep-alive: a ping every PING_INTERVAL_S, the peer dropped after PING_TIMEOUT_S without a pong.
PING_INTERVAL_S = 10.0
PING_TIMEOUT_S = 20.0
#: Bytes queued in a viewer's socket before a send waits (the per-viewer memory bound, with one frame).
WRITE_LIMIT_BYTES = 256 << 10
#: Seconds a closing handshake may take before the socket is dropped (peers that never answer).
CLOSE_TIMEOUT_S = 2.0
#: Connections at once from one IP address.
MAX_PER_IP = 16
#: Seconds a shutdown gives every viewer, all at once, to take its last frames and then Error{SHUTTING_DOWN};
#: a connection still open after that is cut (and logged), so a stalled viewer cannot hold the exit.
SHUTDOWN_DRAIN_S = 2.0

# -- what one connection may cost (server/serve/connection.py enforces them) -------------
# A viewer sends a Hello, now and then a KeyframeRequest or a Ping; an admin tool a
# few WeatherChanges.  Past a budget the connection is told why (RATE_LIMITED) and
# closed: nothing is queued, so one client cannot take the tick away from the others.
#: Messages per second a connection may send, sustained, and at once.
VIEWER_MESSAGES_PER_S = 20.0
VIEWER_MESSAGE_BURST = 50
#: Bytes per second a connection may send, sustained, and at once.
VIEWER_BYTES_PER_S = 16 << 10
VIEWER_BYTE_BURST = 64 << 10
#: KeyframeRequests per second (each one costs a keyframe's bytes), sustained, and at once.
KEYFRAME_REQUESTS_PER_S = 1.0
KEYFRAME_REQUEST_BURST = 10
#: WeatherChanges per second one connection may send, sustained, and at once.
CHANGES_PER_S = 2.0
CHANGE_BURST = 20
#: The largest window a cell-codec stream's zstd frame may have (a single-segment frame's is its content
#: size): what a streaming decoder allocates.  Servers cap the window of larger streams (zstd level 22 would take the
#: whole content); a viewer refuses a frame that needs more as TOO_LARGE.
MAX_STREAM_WINDOW_BYTES = 8 << 20
#: Plain HTTP requests (the viewer page's files) per second from one address, sustained, and at once; past
#: them the answer is 429 with Retry-After.  The page is a handful of files, so a reload costs about 5.
PAGE_GETS_PER_S = 20.0
PAGE_GET_BURST = 40
#: Addresses whose page budget is remembered at once (the least recently seen is forgotten first).
PAGE_BUDGET_ADDRESSES = 4096
#: Deepest nesting of arrays and objects in a WeatherChange's JSON.
MAX_CHANGE_DEPTH = 4
#: Log lines one connection may cause per kind of event, per window.
LOG_LINES_PER_WINDOW = 5
LOG_WINDOW_S = 10.0
