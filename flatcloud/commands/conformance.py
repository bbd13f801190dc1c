"""``flatcloud conformance [-- VIEWER ...]``: holds a cell-codec viewer to the protocol, vectors first, then a live stream.

The viewer under test is a child process (default: flatcloud's own,
``python -m flatcloud.client.conformance``).  It is fed frames on stdin, each
a 4-byte big-endian length then the Frame bytes, and answers one stdout line
per frame (proto/README.md, "Conformance"): ``welcome``, ``scene TICK``,
``TICK HASH`` (the hex BLAKE2b-128 of the atlas it computed) or
``refused REASON``.

1. **Vectors** (proto/vectors/frames.json): each cell stream (8-bit box,
   16-bit gaussian with spread), every payload method, the scene update, and
   every frame that must be refused, each sequence after a Welcome (which
   starts a new replica).
2. **Live**: a daemon started here (``flatcloud serve`` on the built-in scene,
   cell codec, waiting for this viewer) streams ``--live-ticks`` ticks; every
   message it sends is passed on, and every frame's answer must carry the
   frame's tick and atlas hash.

Every mismatch is printed; the exit code is 0 when there is none, else 1.
"""

from __future__ import annotations

import json
import selectors
import shlex
import struct
import subprocess
import sys
import tempfile
import time
from importlib import resources
from pathlib import Path

from flatcloud.core.errors import EXIT_OK, BadInput, Failure

#: Seconds a viewer may take to answer one frame.
ANSWER_TIMEOUT_S = 30.0


def add_arguments(p) -> None:
    from flatcloud.commands import args as a

    p.add_argument("viewer", nargs="*", help="the viewer's command line, after -- (default: flatcloud's own viewer)")
    p.add_argument("--live-ticks", type=a.integer(0, 10_000), default=30,
                   help="ticks of a live stream to check after the vectors (default 30; 0: vectors only)")


class Viewer:
    """The viewer under test: one frame in, one line out."""

    def __init__(self, command: list[str]) -> None:
        try:
            self.proc = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=False)
        except OSError as exc:
            raise BadInput(f"cannot start the viewer {shlex.join(command)}: {exc}") from None
        self.command = command

    def ask(self, frame: bytes) -> str:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        try:
            self.proc.stdin.write(struct.pack(">I", len(frame)) + frame)
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError):
            raise Failure(f"the viewer exited (code {self.proc.poll()}) before reading a frame") from None
        with selectors.DefaultSelector() as sel:
            sel.register(self.proc.stdout, selectors.EVENT_READ)
            if not sel.select(ANSWER_TIMEOUT_S):
                raise Failure(f"the viewer did not answer a frame within {ANSWER_TIMEOUT_S:.0f} s")
        line = self.proc.stdout.readline()
        if not line:
            raise Failure(f"the viewer exited (code {self.proc.wait()}) without answering a frame")
        return line.decode(errors="replace").strip()

    def close(self) -> None:
        if self.proc.stdin is not None:
            try:
                self.proc.stdin.close()
            except OSError:
                pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def expected(msg) -> str:
    """The answer a correct viewer gives to ``msg`` (a vector or a live frame the server sent)."""
    from flatcloud.proto import messages

    if isinstance(msg, messages.Welcome):
        return "welcome"
    if isinstance(msg, messages.SceneUpdate):
        return f"scene {msg.tick}"
    if isinstance(msg, (messages.CellKeyframe, messages.CellDelta)):
        return f"{msg.tick} {msg.atlas_hash.hex()}"
    raise ValueError(f"{type(msg).__name__} is not a cell-codec viewer's frame")


def vector_sequences() -> list[tuple[str, list[tuple[bytes, str]]]]:
    """(label, [(frame bytes, expected answer)]) for every stream, method, update and refusal of the vectors."""
    from flatcloud.proto import messages

    doc = json.loads(resources.files("flatcloud.proto").joinpath("vectors/frames.json").read_text())
    raw = {f["name"]: bytes.fromhex(f["hex"]) for f in doc["frames"]}

    def item(name: str) -> tuple[bytes, str]:
        return raw[name], expected(messages.decode(raw[name], len(raw[name]) + 1))
    out = []
    for bits in doc["cells"]:
        out.append((f"{bits} stream", [item(n) for n in (f"welcome_cells_{bits}", f"cell_keyframe_{bits}",
                                                          f"cell_delta_{bits}", f"cell_delta_{bits}_two_steps")]))
        for method in ("xor", "positions", "runs", "split"):
            out.append((f"{bits} {method}", [item(n) for n in (f"welcome_cells_{bits}", f"cell_keyframe_{bits}",
                                                                f"cell_delta_{bits}_{method}")]))
    out.append(("scene update", [item("welcome_cells_16bit"), item("cell_keyframe_16bit"), item("scene_update_cells")]))
    out.append(("a restart inside a two-step delta", [item(n) for n in ("welcome_cells_8bit", "cell_keyframe_8bit", "cell_delta_8bit",
                                                                         "scene_update_cells_restart", "cell_delta_8bit_restart_inside")]))
    out.append(("smoothing off", [item(n) for n in ("welcome_cells_no_smoothing", "cell_keyframe_no_smoothing", "cell_delta_no_smoothing")]))
    for case in doc["refused"]:
        seq = [item("welcome_cells_8bit")] + ([item(case["after"])] if case["after"] else [])
        out.append((f"refused {case['name']}", [*seq, (bytes.fromhex(case["hex"]), "refused")]))
    return out


def matches(answer: str, want: str) -> bool:
    return answer.split(" ", 1)[0] == "refused" if want == "refused" else answer == want


def live_frames(ticks: int):
    """Every message a daemon started here sends a cell-codec viewer, as bytes, until ``ticks`` frames came."""
    from websockets.sync.client import connect

    from flatcloud.core.ports import ServerDidNotStart, wait_for_port_file
    from flatcloud.proto import messages

    with tempfile.TemporaryDirectory(prefix="flatcloud-conformance-") as tmp:
        port_file = Path(tmp) / "port"
        log = open(Path(tmp) / "server.log", "w+")
        server = subprocess.Popen([sys.executable, "-m", "flatcloud", "serve", "--port", "0", "--port-file", str(port_file),
                                   "--ticks", str(ticks + 5), "--codecs", "cells", "--wait-viewers", "1", "--wait-timeout", "60"],
                                  stdout=log, stderr=subprocess.STDOUT)
        try:
            try:
                port, = wait_for_port_file(port_file, server, 120)
            except ServerDidNotStart:
                log.seek(0)
                said = [ln for ln in log.read().splitlines() if ln.startswith("flatcloud: error:")]
                raise Failure(f"the daemon did not start{': ' + said[-1] if said else ''}") from None
            with connect(f"ws://127.0.0.1:{port}", max_size=None, open_timeout=30) as ws:
                ws.send(messages.encode(messages.Hello(messages.PROTOCOL_VERSION, "", "conformance", (messages.Codec.CELLS,))))
                frames = 0
                deadline = time.monotonic() + 120
                while frames < ticks and time.monotonic() < deadline:
                    data = ws.recv(timeout=30)
                    if isinstance(data, str):
                        raise Failure("the daemon sent a text message")
                    msg = messages.decode(data, len(data) + 1)
                    if isinstance(msg, (messages.Welcome, messages.SceneUpdate, messages.CellKeyframe, messages.CellDelta)):
                        frames += isinstance(msg, (messages.CellKeyframe, messages.CellDelta))
                        yield data, expected(msg)
                    elif isinstance(msg, messages.Error):
                        raise Failure(f"the daemon closed the stream: {msg.code.name} {msg.message}")
        finally:
            from flatcloud.core.ports import stop_process

            stop_process(server)
            log.close()


def run(args) -> int:
    command = list(args.viewer) or [sys.executable, "-m", "flatcloud.client.conformance"]
    checked, mismatches = 0, []
    viewer = Viewer(command)
    try:
        for label, sequence in vector_sequences():
            for i, (frame, want) in enumerate(sequence):
                got = viewer.ask(frame)
                checked += 1
                if not matches(got, want):
                    mismatches.append(f"vectors, {label}, frame {i}: want {want!r}, got {got!r}")
        print(f"conformance: vectors: {checked} frames, {len(mismatches)} mismatches", flush=True)
        if args.live_ticks:
            before = checked
            for frame, want in live_frames(args.live_ticks):
                got = viewer.ask(frame)
                checked += 1
                if not matches(got, want):
                    mismatches.append(f"live stream, frame {checked - before}: want {want!r}, got {got!r}")
            print(f"conformance: live stream: {checked - before} frames", flush=True)
    finally:
        viewer.close()
    for line in mismatches[:50]:
        print(f"  {line}")
    if len(mismatches) > 50:
        print(f"  ... and {len(mismatches) - 50} more")
    verdict = "passes" if not mismatches else "fails"
    print(f"conformance: {shlex.join(command)} {verdict}: {checked} frames checked, {len(mismatches)} mismatches")
    if mismatches:
        raise Failure(f"the viewer gave {len(mismatches)} wrong answers of {checked} (listed above)")
    return EXIT_OK
