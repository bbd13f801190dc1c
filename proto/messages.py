"""Messages of the wire protocol as frozen dataclasses, and their byte codec.

``flatcloud.proto`` is the schema; this module is the only code that touches
the generated ``flatcloud_pb2``.  :func:`encode` turns a message into the
bytes of one WebSocket binary message, :func:`decode` does the reverse and
refuses anything malformed with a :class:`ProtocolError` naming the problem
(never another exception, never a large allocation: the input's size is
checked first).
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass, field

from google.protobuf.message import DecodeError

from flatcloud.core.errors import FlatcloudError
from flatcloud.proto import flatcloud_pb2 as pb
from flatcloud.proto import limits
from flatcloud.proto.atlas import AtlasLayout

PROTOCOL_VERSION = pb.PROTOCOL_VERSION_CURRENT
HASH_BYTES = 16


class ErrorCode(enum.IntEnum):
    UNSPECIFIED = pb.ERROR_UNSPECIFIED
    BAD_FRAME = pb.BAD_FRAME
    UNSUPPORTED_VERSION = pb.UNSUPPORTED_VERSION
    UNAUTHORIZED = pb.UNAUTHORIZED
    UNEXPECTED_MESSAGE = pb.UNEXPECTED_MESSAGE
    TOO_LARGE = pb.TOO_LARGE
    SERVER_FULL = pb.SERVER_FULL
    SHUTTING_DOWN = pb.SHUTTING_DOWN
    INTERNAL = pb.INTERNAL
    RATE_LIMITED = pb.RATE_LIMITED


class Codec(enum.IntEnum):
    """How the server brings a viewer's atlas up to date (proto/README.md, "Codecs")."""

    UNSPECIFIED = pb.CODEC_UNSPECIFIED      # in a Welcome: the Hello listed none, the atlas codec (protocol v1 viewers)
    ATLAS = pb.CODEC_ATLAS
    CELLS = pb.CODEC_CELLS


class ReplayAction(enum.IntEnum):
    """What a ReplayControl asks of a replay (proto/README.md, "Replays")."""

    UNSPECIFIED = pb.REPLAY_ACTION_UNSPECIFIED
    PAUSE = pb.REPLAY_PAUSE
    RESUME = pb.REPLAY_RESUME
    SEEK = pb.REPLAY_SEEK


#: Most codecs a Hello may list; most steps one CellDelta may carry (the server's ring is shorter).
MAX_HELLO_CODECS = 8
MAX_CELL_STEPS = 64

_KERNELS = {"box": pb.KERNEL_BOX, "gaussian": pb.KERNEL_GAUSSIAN}


class ProtocolError(FlatcloudError):
    """Input that breaks the protocol; ``code`` goes into the Error frame sent before closing."""

    def __init__(self, code: ErrorCode, message: str) -> None:
        super().__init__(f"{code.name}: {message}")
        self.code = code
        self.message = message


#: The light a weather has unless its operator sets another (``WeatherService(light=...)``), and
#: the default of every viewer's lighting (``client/lighting.py``'s ``LightSettings``, the
#: ``--light``/``--albedo``/``--extinction`` flags): toward the light (normalised where used),
#: scattering albedo a, extinction e per unit density per cell.
DEFAULT_LIGHT_DIRECTION = (0.4, 0.3, 0.87)
DEFAULT_ALBEDO = 0.9
DEFAULT_EXTINCTION = 4.0


def _unit(v) -> tuple[float, float, float]:
    n = math.sqrt(sum(x * x for x in v))
    return tuple(x / n for x in v)


@dataclass(frozen=True)
class Light:
    """The weather's light as the wire carries it; stored as float32 values, so a round trip is exact.

    The defaults are :data:`DEFAULT_LIGHT_DIRECTION` (made unit length, as the schema asks),
    :data:`DEFAULT_ALBEDO` and :data:`DEFAULT_EXTINCTION`.
    """

    direction: tuple[float, float, float] = field(default_factory=lambda: _unit(DEFAULT_LIGHT_DIRECTION))
    albedo: float = DEFAULT_ALBEDO
    extinction: float = DEFAULT_EXTINCTION

    def __post_init__(self) -> None:
        f32 = lambda x: float(struct.unpack("<f", struct.pack("<f", x))[0])  # noqa: E731
        object.__setattr__(self, "direction", tuple(f32(x) for x in self.direction))
        object.__setattr__(self, "albedo", f32(self.albedo))
        object.__setattr__(self, "extinction", f32(self.extinction))


@dataclass(frozen=True)
class CellSettings:
    """The smoothing and the wind of a scene, as a cell-codec viewer needs them (kernel: "box" or "gaussian")."""

    radius: int = 1
    frames: int = 2
    kernel: str = "box"
    spread: int = 1
    wind: tuple[float, ...] = (0.0,)


@dataclass(frozen=True)
class SceneSummary:
    layout: AtlasLayout
    tick_hz: float
    effects: tuple[str, ...] = ()
    light: Light = field(default_factory=Light)
    seed: int = 0
    name: str = ""
    cells: CellSettings | None = None    # only in what cell-codec viewers are sent


@dataclass(frozen=True)
class Hello:
    protocol_version: int = PROTOCOL_VERSION
    token: str = ""
    viewer_name: str = ""
    codecs: tuple[Codec, ...] = ()       # preferred first; () : the atlas codec, as protocol v1 viewers


@dataclass(frozen=True)
class Welcome:
    scene: SceneSummary
    epoch: int = 0
    server: str = ""
    protocol_version: int = PROTOCOL_VERSION
    codec: Codec = Codec.UNSPECIFIED


@dataclass(frozen=True)
class Keyframe:
    tick: int
    atlas: bytes          # zstd frame of the raw atlas
    atlas_hash: bytes
    sent_at_us: int = 0


@dataclass(frozen=True)
class Delta:
    base_tick: int
    tick: int
    tiles: tuple[int, ...]
    diffs: bytes          # zstd frame of the concatenated per-tile differences
    atlas_hash: bytes
    sent_at_us: int = 0


@dataclass(frozen=True)
class CellKeyframe:
    tick: int
    payload: bytes        # proto/cells.py keyframe payload
    atlas_hash: bytes
    sent_at_us: int = 0


@dataclass(frozen=True)
class CellDelta:
    base_tick: int
    tick: int
    steps: tuple[bytes, ...]   # one cell delta per step, base_tick -> base_tick + 1 first
    atlas_hash: bytes
    sent_at_us: int = 0


@dataclass(frozen=True)
class Error:
    code: ErrorCode
    message: str = ""


@dataclass(frozen=True)
class Ping:
    nonce: int = 0
    sent_at_us: int = 0


@dataclass(frozen=True)
class Pong:
    nonce: int = 0
    sent_at_us: int = 0


@dataclass(frozen=True)
class KeyframeRequest:
    reason: str = ""


@dataclass(frozen=True)
class SceneUpdate:
    tick: int
    scene: SceneSummary


@dataclass(frozen=True)
class WeatherChange:
    admin_token: str
    request_id: int
    change: str           # JSON, see flatcloud.proto


@dataclass(frozen=True)
class ReplayControl:
    admin_token: str
    request_id: int
    action: ReplayAction
    tick: int = 0         # SEEK: where to start again


@dataclass(frozen=True)
class ChangeResult:
    request_id: int
    ok: bool
    message: str = ""
    ellipsoid_id: int = -1
    tick: int = 0


#: The frames that bring a replica to a tick (both codecs' keyframes and deltas).
FRAME_MESSAGES = (Keyframe, Delta, CellKeyframe, CellDelta)

Message = (Hello | Welcome | Keyframe | Delta | Error | Ping | Pong | KeyframeRequest | SceneUpdate | WeatherChange | ChangeResult
           | CellKeyframe | CellDelta | ReplayControl)


# -- encoding -------------------------------------------------------------------

def _layout_pb(layout: AtlasLayout) -> pb.AtlasLayout:
    return pb.AtlasLayout(nx=layout.nx, ny=layout.ny, nz=layout.nz, bits=layout.bits, cols=layout.cols, rows=layout.rows)


def _scene_pb(s: SceneSummary) -> pb.SceneSummary:
    d = s.light.direction
    out = pb.SceneSummary(atlas=_layout_pb(s.layout), tick_hz=s.tick_hz, effects=list(s.effects), seed=s.seed, name=s.name,
                          light=pb.Light(dir_x=d[0], dir_y=d[1], dir_z=d[2], albedo=s.light.albedo, extinction=s.light.extinction))
    if s.cells is not None:
        c = s.cells
        out.cells.CopyFrom(pb.CellSettings(radius=c.radius, frames=c.frames, kernel=_KERNELS[c.kernel], spread=c.spread, wind=list(c.wind)))
    return out


def encode(msg: Message) -> bytes:
    """Bytes of one binary WebSocket message carrying ``msg``."""
    f = pb.Frame()
    match msg:
        case Hello():
            f.hello.CopyFrom(pb.Hello(protocol_version=msg.protocol_version, token=msg.token, viewer_name=msg.viewer_name,
                                      codecs=[int(c) for c in msg.codecs]))
        case Welcome():
            f.welcome.CopyFrom(pb.Welcome(protocol_version=msg.protocol_version, scene=_scene_pb(msg.scene), epoch=msg.epoch, server=msg.server,
                                          codec=int(msg.codec)))
        case CellKeyframe():
            f.cell_keyframe.CopyFrom(pb.CellKeyframe(tick=msg.tick, payload=msg.payload, atlas_hash=msg.atlas_hash, sent_at_us=msg.sent_at_us))
        case CellDelta():
            f.cell_delta.CopyFrom(pb.CellDelta(base_tick=msg.base_tick, tick=msg.tick, steps=list(msg.steps), atlas_hash=msg.atlas_hash,
                                               sent_at_us=msg.sent_at_us))
        case Keyframe():
            f.keyframe.CopyFrom(pb.Keyframe(tick=msg.tick, atlas=msg.atlas, atlas_hash=msg.atlas_hash, sent_at_us=msg.sent_at_us))
        case Delta():
            f.delta.CopyFrom(pb.Delta(base_tick=msg.base_tick, tick=msg.tick, tiles=list(msg.tiles), diffs=msg.diffs,
                                      atlas_hash=msg.atlas_hash, sent_at_us=msg.sent_at_us))
        case Error():
            f.error.CopyFrom(pb.Error(code=int(msg.code), message=msg.message))
        case Ping():
            f.ping.CopyFrom(pb.Ping(nonce=msg.nonce, sent_at_us=msg.sent_at_us))
        case Pong():
            f.pong.CopyFrom(pb.Pong(nonce=msg.nonce, sent_at_us=msg.sent_at_us))
        case KeyframeRequest():
            f.keyframe_request.CopyFrom(pb.KeyframeRequest(reason=msg.reason))
        case SceneUpdate():
            f.scene_update.CopyFrom(pb.SceneUpdate(tick=msg.tick, scene=_scene_pb(msg.scene)))
        case WeatherChange():
            f.weather_change.CopyFrom(pb.WeatherChange(admin_token=msg.admin_token, request_id=msg.request_id, change=msg.change))
        case ReplayControl():
            f.replay_control.CopyFrom(pb.ReplayControl(admin_token=msg.admin_token, request_id=msg.request_id, action=int(msg.action),
                                                       tick=msg.tick))
        case ChangeResult():
            f.change_result.CopyFrom(pb.ChangeResult(request_id=msg.request_id, ok=msg.ok, message=msg.message,
                                                     ellipsoid_id=msg.ellipsoid_id, tick=msg.tick))
        case _:
            raise TypeError(f"not a protocol message: {msg!r}")
    return f.SerializeToString(deterministic=True)


# -- decoding -------------------------------------------------------------------

def _bad(what: str) -> ProtocolError:
    return ProtocolError(ErrorCode.BAD_FRAME, what)


def _text(value: str, name: str, max_bytes: int) -> str:
    if len(value.encode("utf-8")) > max_bytes:
        raise _bad(f"{name} is longer than {max_bytes} bytes")
    return value


def _hash(value: bytes, name: str) -> bytes:
    if len(value) != HASH_BYTES:
        raise _bad(f"{name} must be {HASH_BYTES} bytes, got {len(value)}")
    return bytes(value)


def _layout(p: pb.AtlasLayout) -> AtlasLayout:
    if min(p.nx, p.ny, p.nz) < 1 or max(p.nx, p.ny, p.nz) > limits.MAX_GRID_SIDE or p.nx * p.ny * p.nz > limits.MAX_GRID_CELLS:
        raise _bad(f"atlas volume {p.nx}x{p.ny}x{p.nz} is empty or over the limits")
    if p.bits not in (8, 16):
        raise _bad(f"atlas depth must be 8 or 16 bits, got {p.bits}")
    layout = AtlasLayout(p.nx, p.ny, p.nz, p.bits)
    if (p.cols, p.rows) != (layout.cols, layout.rows):
        raise _bad(f"atlas tile grid {p.cols}x{p.rows} does not match {layout.cols}x{layout.rows} for nz={p.nz}")
    return layout


def _scene(p: pb.SceneSummary) -> SceneSummary:
    if not p.HasField("atlas"):
        raise _bad("scene summary without an atlas layout")
    if not p.tick_hz > 0:
        raise _bad(f"tick rate must be positive, got {p.tick_hz}")
    if len(p.effects) > 32:
        raise _bad("more than 32 effects")
    light = Light((p.light.dir_x, p.light.dir_y, p.light.dir_z), p.light.albedo, p.light.extinction) if p.HasField("light") else Light()
    layout = _layout(p.atlas)
    cells = _cell_settings(p.cells, layout) if p.HasField("cells") else None
    return SceneSummary(layout, p.tick_hz, tuple(_text(e, "effect", 64) for e in p.effects), light, p.seed,
                        _text(p.name, "scene name", 256), cells)


def _cell_settings(p: pb.CellSettings, layout: AtlasLayout) -> CellSettings:
    """The scene format's own bounds (server/sim/scene.py): a viewer never smooths what a scene could not ask for."""
    kernel = {v: k for k, v in _KERNELS.items()}.get(p.kernel)
    if kernel is None:
        raise _bad(f"unknown smoothing kernel {p.kernel}")
    if p.radius > limits.MAX_SMOOTHING_RADIUS or not 1 <= p.frames <= limits.MAX_SMOOTHING_FRAMES \
            or not 1 <= p.spread <= limits.MAX_SMOOTHING_SPREAD:
        raise _bad(f"smoothing radius {p.radius} / frames {p.frames} / spread {p.spread} outside the scene limits")
    taps = 2 * p.radius + 1
    space = taps if kernel == "box" else 2 ** (taps - 1)
    time_w = p.frames if kernel == "box" else 2 ** (p.frames - 1)
    if space ** 3 * time_w * p.spread >= limits.MAX_SMOOTHING_WEIGHT:
        raise _bad("smoothing weights sum over the 32-bit limit")
    wind = tuple(p.wind)
    if not 1 <= len(wind) <= layout.nz or not all(math.isfinite(v) and abs(v) <= layout.nx for v in wind):
        raise _bad(f"wind of {len(wind)} speeds: needs 1..{layout.nz} finite speeds of at most {layout.nx} cells per tick")
    return CellSettings(p.radius, p.frames, kernel, p.spread, wind)


def _tiles(values) -> tuple[int, ...]:
    tiles = tuple(values)
    if len(tiles) > limits.MAX_GRID_SIDE:
        raise _bad(f"{len(tiles)} tiles listed, more than any atlas has")
    if any(b <= a for a, b in zip(tiles, tiles[1:])):
        raise _bad("tile indices must be strictly increasing")
    return tiles


def _parse(data: bytes, max_size: int):
    """The frame's body kind and its protobuf message; sizes checked before parsing."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise _bad("frames are binary messages")
    if len(data) > max_size:
        raise ProtocolError(ErrorCode.TOO_LARGE, f"frame of {len(data)} bytes is over the {max_size}-byte limit")
    f = pb.Frame()
    try:
        f.ParseFromString(bytes(data))
    except (DecodeError, RuntimeWarning, ValueError) as exc:
        raise _bad(f"not a flatcloud frame ({exc})") from None
    kind = f.WhichOneof("body")
    if kind is None:
        raise _bad("empty frame")
    return kind, getattr(f, kind)


#: Bodies that carry a tick (and those a base tick), for :func:`frame_kind`.
_TICKED = {"keyframe", "delta", "cell_keyframe", "cell_delta", "scene_update"}
_BASED = {"delta", "cell_delta"}


def frame_kind(data: bytes, max_size: int = limits.MAX_FRAME_BYTES) -> tuple[str, int | None, int | None]:
    """A frame's body kind (the schema's field name: ``keyframe``, ``cell_delta``, ``error``, ...), its tick and
    its base tick (None where the kind has none), without validating or copying the payload: what a relay
    checks before it forwards bytes.  :class:`ProtocolError` when ``data`` is no frame."""
    kind, body = _parse(data, max_size)
    return kind, body.tick if kind in _TICKED else None, body.base_tick if kind in _BASED else None


def decode(data: bytes, max_size: int = limits.MAX_FRAME_BYTES) -> Message:
    """Parse one frame; raise :class:`ProtocolError` for anything that is not a valid message."""
    kind, m = _parse(data, max_size)
    match kind:
        case "hello":
            if len(m.codecs) > MAX_HELLO_CODECS:
                raise _bad(f"hello lists {len(m.codecs)} codecs, at most {MAX_HELLO_CODECS}")
            codecs = tuple(Codec(c) for c in m.codecs if c in (Codec.ATLAS, Codec.CELLS))   # unknown (newer) codecs are ignored
            return Hello(m.protocol_version, _text(m.token, "token", limits.MAX_TOKEN_BYTES), _text(m.viewer_name, "viewer name", limits.MAX_VIEWER_NAME_BYTES),
                         codecs)
        case "welcome":
            if not m.HasField("scene"):
                raise _bad("welcome without a scene summary")
            if m.codec not in Codec._value2member_map_:
                raise _bad(f"welcome picks unknown codec {m.codec}")
            codec = Codec(m.codec)
            scene = _scene(m.scene)
            if (codec is Codec.CELLS) != (scene.cells is not None):
                raise _bad("a welcome picks the cell codec exactly when its scene carries cell settings")
            return Welcome(scene, m.epoch, _text(m.server, "server", 256), m.protocol_version, codec)
        case "cell_keyframe":
            return CellKeyframe(m.tick, bytes(m.payload), _hash(m.atlas_hash, "atlas hash"), m.sent_at_us)
        case "cell_delta":
            if m.base_tick >= m.tick:
                raise _bad(f"cell delta from tick {m.base_tick} to tick {m.tick} does not go forward")
            if m.tick - m.base_tick > MAX_CELL_STEPS:
                raise _bad(f"cell delta spans {m.tick - m.base_tick} ticks, at most {MAX_CELL_STEPS}")
            if len(m.steps) != m.tick - m.base_tick:
                raise _bad(f"cell delta from tick {m.base_tick} to {m.tick} carries {len(m.steps)} steps, it needs {m.tick - m.base_tick}")
            return CellDelta(m.base_tick, m.tick, tuple(bytes(x) for x in m.steps), _hash(m.atlas_hash, "atlas hash"), m.sent_at_us)
        case "keyframe":
            return Keyframe(m.tick, bytes(m.atlas), _hash(m.atlas_hash, "atlas hash"), m.sent_at_us)
        case "delta":
            if m.base_tick >= m.tick:
                raise _bad(f"delta from tick {m.base_tick} to tick {m.tick} does not go forward")
            return Delta(m.base_tick, m.tick, _tiles(m.tiles), bytes(m.diffs), _hash(m.atlas_hash, "atlas hash"), m.sent_at_us)
        case "error":
            code = ErrorCode(m.code) if m.code in ErrorCode._value2member_map_ else ErrorCode.UNSPECIFIED
            return Error(code, _text(m.message, "error message", 4096))
        case "ping":
            return Ping(m.nonce, m.sent_at_us)
        case "pong":
            return Pong(m.nonce, m.sent_at_us)
        case "keyframe_request":
            return KeyframeRequest(_text(m.reason, "reason", 256))
        case "scene_update":
            if not m.HasField("scene"):
                raise _bad("scene update without a scene summary")
            return SceneUpdate(m.tick, _scene(m.scene))
        case "weather_change":
            return WeatherChange(_text(m.admin_token, "admin token", limits.MAX_TOKEN_BYTES), m.request_id,
                                 _text(m.change, "change", limits.MAX_CHANGE_BYTES))
        case "replay_control":
            if m.action not in tuple(ReplayAction) or m.action == ReplayAction.UNSPECIFIED:
                raise _bad(f"replay control with action {m.action}, not pause, resume or seek")
            return ReplayControl(_text(m.admin_token, "admin token", limits.MAX_TOKEN_BYTES), m.request_id, ReplayAction(m.action), m.tick)
        case "change_result":
            return ChangeResult(m.request_id, m.ok, _text(m.message, "message", 4096), m.ellipsoid_id, m.tick)
    raise _bad(f"unknown frame body {kind}")   # a newer schema than this build knows
