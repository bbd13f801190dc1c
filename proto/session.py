"""Sans-I/O session state machines: bytes in, events out, bytes to send.

Theory of operation
-------------------
A session is one WebSocket connection; each binary message is one frame
(:mod:`flatcloud.proto.messages`).  Both ends feed whole received messages to
``receive(data)`` and get a list of events back; whatever they must send
(the viewer's Hello, from the start; answers; errors) is queued and collected
with ``data_to_send()``.  No sockets, clocks or threads here: the asyncio
layers in ``flatcloud.server`` and ``flatcloud.client`` only move bytes.
Each side has one table below, and the code follows its rows; a
message a table does not list for the current state closes the session with
``UNEXPECTED_MESSAGE``.  "Open" is any state but CLOSED; once CLOSED,
``receive`` ignores everything.

Viewer side (``ViewerSession``; constructing it queues the Hello)::

    state            input                          -> state            effect
    AWAIT_WELCOME    Welcome (our version)          -> AWAIT_KEYFRAME   event
    AWAIT_WELCOME    Welcome (another version)      -> CLOSED           Error{UNSUPPORTED_VERSION} queued, Violation event
    AWAIT_KEYFRAME   Keyframe | CellKeyframe        -> STREAMING        event
    AWAIT_KEYFRAME   Delta | CellDelta              -> AWAIT_KEYFRAME   dropped (no baseline yet)
    STREAMING        Keyframe | Delta | CellKeyframe | CellDelta -> STREAMING event
    (a frame of the codec the Welcome did not pick closes the session as unexpected)
    AWAIT_KEYFRAME | STREAMING
                     SceneUpdate | Pong | ChangeResult -> same          event
    any open         Ping                           -> same             Pong queued
    any open         Error                          -> CLOSED           Closed event
    any open         anything else / malformed      -> CLOSED           Error queued, Violation event
    AWAIT_KEYFRAME | STREAMING
                     request_keyframe()             -> AWAIT_KEYFRAME   KeyframeRequest queued
                     change_weather()               -> same             WeatherChange queued
                     control_replay()               -> same             ReplayControl queued
    any open         ping()                         -> same             Ping queued

Server side (``ServerSession``)::

    AWAIT_HELLO      Hello (the first, our version) -> AWAIT_HELLO      event; the server calls accept() or reject()
    AWAIT_HELLO      Hello (another version)        -> CLOSED           Error{UNSUPPORTED_VERSION} queued, Violation event
    AWAIT_HELLO      accept(welcome), after a Hello -> STREAMING        Welcome queued (RuntimeError otherwise)
    any open         reject(code, why)              -> CLOSED           Error queued
    STREAMING        KeyframeRequest | Pong | WeatherChange | ReplayControl -> STREAMING event (the server checks the admin token)
    STREAMING        send(msg) | send_encoded(data) -> STREAMING        frame queued (RuntimeError in other states)
    (the server picks the codec before accept(): ``pick_codec(hello.codecs, offered)``)
    any open         Ping                           -> same             Pong queued
    any open         Error                          -> CLOSED           Closed event
    any open         anything else / malformed      -> CLOSED           Error queued, Violation event

Frames over ``max_frame`` bytes (the server's default: ``MAX_CLIENT_FRAME_BYTES``; the
viewer's: ``MAX_FRAME_BYTES`` until it knows the atlas, then ``max_frame_bytes`` of it,
see :mod:`flatcloud.proto.limits`) count as malformed, with the code ``TOO_LARGE``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from flatcloud.proto import limits
from flatcloud.proto.messages import (
    PROTOCOL_VERSION, CellDelta, CellKeyframe, ChangeResult, Codec, Delta, Error, ErrorCode, Hello, Keyframe, KeyframeRequest,
    Message, Ping, Pong, ProtocolError, ReplayAction, ReplayControl, SceneUpdate, WeatherChange, Welcome, decode, encode,
)


def pick_codec(accepted: tuple[Codec, ...], offered: tuple[Codec, ...]) -> Codec:
    """The codec the server uses for a viewer that listed ``accepted`` (preferred first), of those it ``offered``.

    A viewer that lists none (protocol v1) gets the atlas codec and a Welcome without a codec
    (``UNSPECIFIED``), byte for byte what it always got.  Otherwise: the cell codec when both sides
    have it, else the atlas codec when both have it, else the viewer's first (the server then
    refuses it: no common codec).
    """
    if not accepted:
        return Codec.UNSPECIFIED
    for codec in (Codec.CELLS, Codec.ATLAS):
        if codec in accepted and codec in offered:
            return codec
    return accepted[0]


class State(enum.Enum):
    AWAIT_HELLO = "await hello"
    AWAIT_WELCOME = "await welcome"
    AWAIT_KEYFRAME = "await keyframe"
    STREAMING = "streaming"
    CLOSED = "closed"


@dataclass(frozen=True)
class Violation:
    """The peer broke the protocol; an Error frame is queued and the session is closed."""

    code: ErrorCode
    message: str


@dataclass(frozen=True)
class Closed:
    """The peer sent an Error and is closing."""

    code: ErrorCode
    message: str


Event = Message | Violation | Closed


class _Session:
    def __init__(self, state: State, max_frame: int) -> None:
        self.state = state
        self.max_frame = max_frame
        self._out: list[bytes] = []

    def data_to_send(self) -> list[bytes]:
        out, self._out = self._out, []
        return out

    def _queue(self, msg: Message) -> None:
        self._out.append(encode(msg))

    def close_with(self, code: ErrorCode, message: str) -> Violation:
        """Queue an Error frame and close (also used by the I/O layer for its own reasons)."""
        if self.state is not State.CLOSED:
            self._queue(Error(code, message))
            self.state = State.CLOSED
        return Violation(code, message)

    @property
    def closed(self) -> bool:
        return self.state is State.CLOSED

    def receive(self, data: bytes) -> list[Event]:
        if self.state is State.CLOSED:
            return []
        try:
            msg = decode(data, self.max_frame)
        except ProtocolError as exc:
            return [self.close_with(exc.code, exc.message)]
        if isinstance(msg, Error):
            self.state = State.CLOSED
            return [Closed(msg.code, msg.message)]
        if isinstance(msg, Ping):
            self._queue(Pong(msg.nonce, msg.sent_at_us))
            return []
        return self._handle(msg)

    def _unexpected(self, msg: Message) -> list[Event]:
        return [self.close_with(ErrorCode.UNEXPECTED_MESSAGE, f"{type(msg).__name__} is not expected while {self.state.value}")]

    def _handle(self, msg: Message) -> list[Event]:
        raise NotImplementedError


class ViewerSession(_Session):
    """The viewer's end.  Call :meth:`hello` once, send its bytes, then feed received frames."""

    def __init__(self, token: str = "", viewer_name: str = "", max_frame: int = limits.MAX_FRAME_BYTES,
                 codecs: tuple[Codec, ...] = ()) -> None:
        super().__init__(State.AWAIT_WELCOME, max_frame)
        self._queue(Hello(PROTOCOL_VERSION, token, viewer_name, tuple(codecs)))
        self.codecs = tuple(codecs)
        self.welcome: Welcome | None = None

    @property
    def cells(self) -> bool:
        """True when the Welcome picked the cell codec."""
        return self.welcome is not None and self.welcome.codec is Codec.CELLS

    def request_keyframe(self, reason: str) -> None:
        if self.state in (State.STREAMING, State.AWAIT_KEYFRAME):
            self._queue(KeyframeRequest(reason))
            self.state = State.AWAIT_KEYFRAME

    def change_weather(self, admin_token: str, request_id: int, change: str) -> None:
        if self.state in (State.STREAMING, State.AWAIT_KEYFRAME):
            self._queue(WeatherChange(admin_token, request_id, change))

    def control_replay(self, admin_token: str, request_id: int, action: ReplayAction, tick: int = 0) -> None:
        if self.state in (State.STREAMING, State.AWAIT_KEYFRAME):
            self._queue(ReplayControl(admin_token, request_id, action, tick))

    def ping(self, nonce: int, sent_at_us: int) -> None:
        if not self.closed:
            self._queue(Ping(nonce, sent_at_us))

    def _handle(self, msg: Message) -> list[Event]:
        match self.state, msg:
            case State.AWAIT_WELCOME, Welcome():
                if msg.protocol_version != PROTOCOL_VERSION:
                    return [self.close_with(ErrorCode.UNSUPPORTED_VERSION, f"server speaks version {msg.protocol_version}, this viewer {PROTOCOL_VERSION}")]
                picked = Codec.ATLAS if msg.codec is Codec.UNSPECIFIED else msg.codec
                if self.codecs and picked not in self.codecs or not self.codecs and msg.codec is not Codec.UNSPECIFIED:
                    return [self.close_with(ErrorCode.BAD_FRAME, f"server picked codec {picked.name}, this viewer asked for "
                                                                 f"{', '.join(c.name for c in self.codecs) or 'none'}")]
                self.welcome = msg
                self.state = State.AWAIT_KEYFRAME
                return [msg]
            case State.AWAIT_KEYFRAME | State.STREAMING, Keyframe() if not self.cells:
                self.state = State.STREAMING
                return [msg]
            case State.AWAIT_KEYFRAME | State.STREAMING, CellKeyframe() if self.cells:
                self.state = State.STREAMING
                return [msg]
            case State.AWAIT_KEYFRAME, Delta() | CellDelta():
                return []            # sent before our keyframe request arrived: no baseline to apply it to
            case State.STREAMING, Delta() if not self.cells:
                return [msg]
            case State.STREAMING, CellDelta() if self.cells:
                return [msg]
            case State.AWAIT_KEYFRAME | State.STREAMING, SceneUpdate() | Pong() | ChangeResult():
                return [msg]
        return self._unexpected(msg)


class ServerSession(_Session):
    """The server's end of one viewer connection."""

    def __init__(self, max_frame: int = limits.MAX_CLIENT_FRAME_BYTES) -> None:
        super().__init__(State.AWAIT_HELLO, max_frame)
        self.hello: Hello | None = None

    def accept(self, welcome: Welcome) -> None:
        if self.state is not State.AWAIT_HELLO or self.hello is None:
            raise RuntimeError(f"accept() while {self.state.value}")
        self._queue(welcome)
        self.state = State.STREAMING

    def reject(self, code: ErrorCode, message: str) -> None:
        self.close_with(code, message)

    def send(self, msg: Keyframe | Delta | CellKeyframe | CellDelta | SceneUpdate | Ping | ChangeResult) -> None:
        if self.state is not State.STREAMING:
            raise RuntimeError(f"cannot send {type(msg).__name__} while {self.state.value}")
        self._queue(msg)

    def send_encoded(self, data: bytes) -> None:
        """Queue a frame encoded once and shared by many viewers."""
        if self.state is not State.STREAMING:
            raise RuntimeError(f"cannot send while {self.state.value}")
        self._out.append(data)

    def _handle(self, msg: Message) -> list[Event]:
        match self.state, msg:
            case State.AWAIT_HELLO, Hello() if self.hello is None:
                if msg.protocol_version != PROTOCOL_VERSION:
                    return [self.close_with(ErrorCode.UNSUPPORTED_VERSION, f"viewer speaks version {msg.protocol_version}, this server {PROTOCOL_VERSION}")]
                self.hello = msg
                return [msg]
            case State.STREAMING, KeyframeRequest() | Pong() | WeatherChange() | ReplayControl():
                return [msg]
        return self._unexpected(msg)
