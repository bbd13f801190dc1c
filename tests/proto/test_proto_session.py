"""Session state tables, driven with bytes only (no sockets)."""

from __future__ import annotations

import pytest

from flatcloud.proto import messages
from flatcloud.proto.atlas import AtlasLayout
from flatcloud.proto.session import Closed, ServerSession, State, ViewerSession, Violation

LAYOUT = AtlasLayout(4, 2, 3)
WELCOME = messages.Welcome(messages.SceneSummary(LAYOUT, 20.0), epoch=1)
KEY = messages.Keyframe(5, b"k", b"h" * 16)
DELTA = messages.Delta(5, 6, (), b"d", b"h" * 16)


def wire(*msgs) -> list[bytes]:
    return [messages.encode(x) for x in msgs]


def decoded(session) -> list:
    return [messages.decode(b) for b in session.data_to_send()]


def test_viewer_happy_path():
    v = ViewerSession(token="t", viewer_name="a")
    assert decoded(v) == [messages.Hello(messages.PROTOCOL_VERSION, "t", "a")]
    assert v.state is State.AWAIT_WELCOME
    assert v.receive(messages.encode(WELCOME)) == [WELCOME] and v.state is State.AWAIT_KEYFRAME
    assert v.receive(messages.encode(DELTA)) == []                  # no baseline yet: dropped
    assert v.receive(messages.encode(KEY)) == [KEY] and v.state is State.STREAMING
    assert v.receive(messages.encode(DELTA)) == [DELTA]
    assert v.receive(messages.encode(messages.Ping(3, 4))) == [] and decoded(v) == [messages.Pong(3, 4)]
    v.request_keyframe("hash mismatch")
    assert decoded(v) == [messages.KeyframeRequest("hash mismatch")] and v.state is State.AWAIT_KEYFRAME
    assert v.receive(messages.encode(messages.Error(messages.ErrorCode.SHUTTING_DOWN, "bye"))) == [Closed(messages.ErrorCode.SHUTTING_DOWN, "bye")]
    assert v.closed and v.receive(messages.encode(KEY)) == []


@pytest.mark.parametrize("first", [KEY, DELTA, messages.Hello(), messages.KeyframeRequest()], ids=lambda x: type(x).__name__)
def test_viewer_refuses_out_of_order_messages(first):
    v = ViewerSession()
    v.data_to_send()
    (event,) = v.receive(messages.encode(first))
    assert isinstance(event, Violation) and event.code is messages.ErrorCode.UNEXPECTED_MESSAGE
    assert v.closed and isinstance(decoded(v)[0], messages.Error)


def test_viewer_refuses_other_protocol_version():
    v = ViewerSession()
    (event,) = v.receive(messages.encode(messages.Welcome(WELCOME.scene, protocol_version=2)))
    assert event.code is messages.ErrorCode.UNSUPPORTED_VERSION and v.closed


def test_server_happy_path():
    s = ServerSession()
    hello = messages.Hello(messages.PROTOCOL_VERSION, "", "a")
    assert s.receive(messages.encode(hello)) == [hello] and s.state is State.AWAIT_HELLO
    s.accept(WELCOME)
    assert decoded(s) == [WELCOME] and s.state is State.STREAMING
    s.send(KEY)
    s.send_encoded(messages.encode(DELTA))
    assert decoded(s) == [KEY, DELTA]
    assert s.receive(messages.encode(messages.KeyframeRequest("x"))) == [messages.KeyframeRequest("x")]
    assert s.receive(messages.encode(messages.Ping(1, 2))) == [] and decoded(s) == [messages.Pong(1, 2)]


@pytest.mark.parametrize("msgs", [
    [messages.KeyframeRequest()], [messages.Ping(), messages.Welcome(WELCOME.scene)], [messages.Hello(), messages.Hello()], [KEY],
], ids=["request before hello", "welcome from viewer", "two hellos", "keyframe from viewer"])
def test_server_refuses_unexpected_messages(msgs):
    s = ServerSession()
    events = [e for data in wire(*msgs) for e in s.receive(data)]
    assert isinstance(events[-1], Violation) and s.closed
    assert isinstance(decoded(s)[-1], messages.Error)
    with pytest.raises(RuntimeError):
        s.send(KEY)


def test_server_reject_sends_error_and_closes():
    s = ServerSession()
    s.receive(messages.encode(messages.Hello(messages.PROTOCOL_VERSION, "bad")))
    s.reject(messages.ErrorCode.UNAUTHORIZED, "wrong token")
    assert decoded(s) == [messages.Error(messages.ErrorCode.UNAUTHORIZED, "wrong token")] and s.closed


def test_server_refuses_garbage_and_oversize():
    s = ServerSession(max_frame=64)
    (event,) = s.receive(b"\x00" * 65)
    assert event.code is messages.ErrorCode.TOO_LARGE and s.closed
    s = ServerSession()
    (event,) = s.receive(b"\x07garbage")
    assert event.code is messages.ErrorCode.BAD_FRAME


def test_split_inputs_give_the_same_events():
    # Each WebSocket message is one frame; a frame cut anywhere is refused, never half-applied.
    data = messages.encode(messages.Hello(messages.PROTOCOL_VERSION, "tok", "name"))
    for cut in range(1, len(data)):
        s = ServerSession()
        events = s.receive(data[:cut])
        assert len(events) == 1 and isinstance(events[0], Violation) and s.hello is None


@pytest.mark.parametrize("msg", [messages.SceneUpdate(1, WELCOME.scene), messages.Pong(1, 2), messages.ChangeResult(1, True)], ids=lambda x: type(x).__name__)
def test_viewer_takes_updates_only_once_welcomed(msg):
    """The table's row: AWAIT_KEYFRAME | STREAMING, not AWAIT_WELCOME (which the old docstring's "any open" claimed)."""
    early = ViewerSession()
    (event,) = early.receive(messages.encode(msg))
    assert isinstance(event, Violation) and event.code is messages.ErrorCode.UNEXPECTED_MESSAGE and early.closed
    v = ViewerSession()
    v.receive(messages.encode(WELCOME))
    assert v.receive(messages.encode(msg)) == [msg] and v.state is State.AWAIT_KEYFRAME
    v.receive(messages.encode(KEY))
    assert v.receive(messages.encode(msg)) == [msg] and v.state is State.STREAMING


def test_viewer_asks_again_while_awaiting_a_keyframe():
    v = ViewerSession()
    v.receive(messages.encode(WELCOME))
    v.data_to_send()
    v.request_keyframe("again")
    v.change_weather("admin", 3, "{}")
    assert decoded(v) == [messages.KeyframeRequest("again"), messages.WeatherChange("admin", 3, "{}")] and v.state is State.AWAIT_KEYFRAME
    early = ViewerSession()
    early.data_to_send()
    early.request_keyframe("too soon")
    early.change_weather("admin", 4, "{}")
    assert decoded(early) == [] and early.state is State.AWAIT_WELCOME
