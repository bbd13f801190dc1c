"""The browser viewer in headless Chromium against a live ``flatcloud serve``.

The page comes from the stream's own port (server/serve/page.py); its replica hash at
a tick must be the hash of that tick's atlas simulated here, its picture must
match ``flatcloud render`` of the same state, camera and light (moderngl, in its
own process: the session's GL context is left alone), a wrong
token must show a message and no weather, and after a server restart it must
resync.  Chromium is Debian's (``.ci/run`` and ``make test`` install it as
root); without it these tests skip, saying so.  Playwright drives it with
``executable_path`` (no browser download).
"""

from __future__ import annotations

import base64
import hashlib
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from helpers import ROOT, offline_atlases, start_daemon

from flatcloud.server.serve import page as page_module
from flatcloud.server.sim.scene import default_scene_text, parse_scene

WEB = ROOT / "client" / "web"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
#: What the page's picture may differ from the moderngl renderer's over the cloud's pixels (sRGB 8-bit, 0..1 units).
MAX_RMSE = 0.02
SIZE = (256, 192)
PAGE_TIMEOUT_S = 90.0
CAMERA = "orbit:-60,20,0.7"

pytestmark = pytest.mark.slow


def _scene_text() -> str:
    """The built-in scene, smaller and slower (SwiftShader draws on the CPU, two cores shared)."""
    text = default_scene_text()
    for old, new in (("size = [64, 64, 32]", "size = [40, 32, 16]"), ("tick_hz = 20", "tick_hz = 4"),
                     ("center = [32, 32, 10]", "center = [20, 16, 6]"), ("radii = [20, 16, 6]", "radii = [14, 10, 4]")):
        assert old in text, f"the built-in scene changed: {old!r} not found"
        text = text.replace(old, new)
    return text


@pytest.fixture(scope="module")
def built_page():
    """The bundle in client/web/dist (``make web`` builds it; built here when missing)."""
    if not (page_module.page_root() / "index.html").is_file():
        npm = shutil.which("npm")
        assert npm, "the browser viewer is not built and npm is missing: run make web"
        subprocess.run([npm, "ci", "--no-audit", "--no-fund", "--ignore-scripts"], cwd=WEB, check=True, capture_output=True)
        subprocess.run(["node", "build.mjs"], cwd=WEB, check=True, capture_output=True)
    return page_module.page_root()


@pytest.fixture(scope="module")
def browser(built_page):
    if CHROMIUM is None:
        pytest.skip("chromium is not installed (.ci/run installs Debian's chromium when it runs as root)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright (the test extra) is not installed")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=[
            "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-sandbox", "--no-first-run", "--disable-quic",
            "--disable-background-networking", "--disable-component-update", "--disable-sync"])
        yield b
        b.close()


@pytest.fixture
def scene_file(tmp_path):
    path = tmp_path / "scene.toml"
    path.write_text(_scene_text())
    return path


def _open(browser, url):
    page = browser.new_page(viewport={"width": SIZE[0], "height": SIZE[1]})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(url)
    return page, errors


def _wait(page, predicate_js: str, what: str, errors, timeout=PAGE_TIMEOUT_S):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if page.evaluate(f"() => {{ const s = window.flatcloud; return !!(s && ({predicate_js})); }}"):
            return page.evaluate("() => ({...window.flatcloud, decodeMs: null})")
        assert not errors, f"the page failed: {errors}"
        time.sleep(0.2)
    state = page.evaluate("() => window.flatcloud && {...window.flatcloud, decodeMs: null, hashes: null}")
    raise AssertionError(f"the page never got to: {what}; its state: {state}")


def _hash(atlas: np.ndarray) -> str:
    return hashlib.blake2b(np.ascontiguousarray(atlas).tobytes(), digest_size=16).hexdigest()


def _canvas_srgb(page, png: Path) -> np.ndarray:
    """The canvas's pixels (H, W, 3) in 0..1, read through toDataURL (the HUD is not in it)."""
    import OpenImageIO as oiio

    url = page.evaluate("() => document.getElementById('view').toDataURL('image/png')")
    png.write_bytes(base64.b64decode(url.split(",", 1)[1]))
    inp = oiio.ImageInput.open(str(png))
    pixels = inp.read_image(format="uint8")
    inp.close()
    return np.asarray(pixels[..., :3], dtype=np.float64) / 255.0


def test_page_served_on_the_stream_port(tmp_path, built_page, scene_file):
    """GET / is the page, its assets have their content types, paths outside the bundle are refused."""
    import urllib.error
    import urllib.request

    server, (port,) = start_daemon(tmp_path, "--port", "0", str(scene_file))
    try:
        base = f"http://127.0.0.1:{port}"
        with urllib.request.urlopen(base + "/") as r:
            assert r.headers["Content-Type"].startswith("text/html")
            assert b'src="app.js"' in r.read()
            csp = r.headers["Content-Security-Policy"]
            assert "default-src 'none'" in csp
            # WebSockets to this server only, not to any host (the policy used to say ws: wss:)
            assert f"connect-src 'self' ws://127.0.0.1:{port} wss://127.0.0.1:{port};" in csp
            assert "ws: " not in csp and "wss:;" not in csp
        with urllib.request.urlopen(base + "/app.js") as r:
            assert r.headers["Content-Type"].startswith("text/javascript")
        with urllib.request.urlopen(base + "/style.css") as r:
            assert r.headers["Content-Type"].startswith("text/css")
        for bad in ("/../pyproject.toml", "/%2e%2e/%2e%2e/pyproject.toml", "/..%2fpyproject.toml", "/.gitignore", "/nothing.js",
                    "//etc/passwd", "/a\\..\\b"):
            req = urllib.request.Request(base + bad)
            with pytest.raises(urllib.error.HTTPError) as err:
                urllib.request.urlopen(req)
            assert err.value.code == 404, bad
    finally:
        server.terminate()
        server.wait(timeout=30)


def test_resolve_refuses_traversal(tmp_path):
    root = tmp_path / "dist"
    root.mkdir()
    (root / "index.html").write_text("page")
    (root / "app.js").write_text("js")
    (tmp_path / "secret").write_text("no")
    assert page_module.resolve("/", root).name == "index.html"
    assert page_module.resolve("/app.js?v=1", root).name == "app.js"
    for bad in ("/../secret", "/%2e%2e/secret", "/./app.js", "//app.js", "/app.js/", "app.js", "/x/../app.js", "/%00", "/.." + "/" * 300):
        assert page_module.resolve(bad, root) is None, bad
    assert page_module.respond("/", tmp_path / "not-built").status_code == 503


def test_page_gets_have_a_budget_per_address(tmp_path):
    """Issue 19, item 12: page GETs had no limit (1.3 GB in 8 s from one client)."""
    from types import SimpleNamespace

    from websockets.datastructures import Headers
    from websockets.http11 import Request

    from flatcloud.proto import limits
    from flatcloud.server.serve.stats import ServiceStats

    root = tmp_path / "dist"
    root.mkdir()
    (root / "index.html").write_text("page")
    now = [0.0]
    stats = ServiceStats()
    pages = page_module.PageServer(root, stats, clock=lambda: now[0])
    get = Request("/", Headers([("Host", "127.0.0.1:1")]))
    a, b = SimpleNamespace(remote_address=("10.0.0.1", 5)), SimpleNamespace(remote_address=("10.0.0.2", 5))
    codes = [pages(a, get).status_code for _ in range(limits.PAGE_GET_BURST + 5)]
    assert codes == [200] * limits.PAGE_GET_BURST + [429] * 5
    refused = pages(a, get)
    assert refused.headers["Retry-After"] == "1" and b"too many requests" in refused.body
    assert pages(b, get).status_code == 200                         # another address has its own budget
    now[0] += 1.0                                                   # a second later: the sustained rate again
    assert [pages(a, get).status_code for _ in range(int(limits.PAGE_GETS_PER_S) + 1)] == [200] * 20 + [429]
    assert stats.rejected == {"page_rate": 7}
    upgrade = Request("/", Headers([("Host", "x"), ("Upgrade", "websocket")]))
    assert pages(a, upgrade) is None                                # the stream is never refused here (its own budgets)


def test_the_policy_names_only_a_host_it_can_trust():
    assert "connect-src 'self' ws://[::1]:8765 wss://[::1]:8765;" in page_module.policy("[::1]:8765")
    assert "connect-src 'self' ws://weather.example:443 wss://weather.example:443;" in page_module.policy("weather.example:443")
    for bad in (None, "", "evil.example; script-src *", "a b", "x" * 300, "host:99999999", "[::1"):
        assert "connect-src 'self';" in page_module.policy(bad), bad


def _render(tmp_path, scene_file, tick: int, mode: str, normalisation: str) -> np.ndarray:
    """``flatcloud render`` of the scene after ``tick`` ticks (moderngl, in its own process), sRGB 0..1."""
    from flatcloud.core.files import read_image

    out = tmp_path / f"render-{mode}-{normalisation}.png"
    subprocess.run([sys.executable, "-m", "flatcloud", "render", str(scene_file), "--ticks", str(tick), "--out", str(out),
                    "--camera", CAMERA, "--size", f"{SIZE[0]}x{SIZE[1]}", "--mode", mode, "--normalisation", normalisation],
                   check=True, capture_output=True, timeout=300)
    return np.asarray(read_image(out)[..., :3], dtype=np.float64) / 255.0


@pytest.mark.parametrize("mode,normalisation", [("forward", "normalised"), ("forward", "paper"), ("single", "normalised"),
                                                ("shadows", "normalised"), ("unlit", "normalised")])
def test_page_replica_and_picture_match(tmp_path, browser, scene_file, mode, normalisation):
    """The page's hash at its tick is the hash of that tick's atlas simulated here, and its picture
    is ``flatcloud render``'s of that state (same camera, light, mode, slices, sky) within MAX_RMSE."""
    scene = parse_scene(scene_file.read_text(), str(scene_file))
    server, (port,) = start_daemon(tmp_path, "--port", "0", str(scene_file))
    try:
        page, errors = _open(browser, f"http://127.0.0.1:{port}/#camera={CAMERA}&mode={mode}&normalisation={normalisation}&codec=atlas")
        state = _wait(page, "s.shownTick !== null && s.shownTick >= 3 && s.frames > 2", "a shown replica at tick 3 or later", errors)
        page.evaluate("() => { window.flatcloud.hold = true; }")
        frames = page.evaluate("() => window.flatcloud.frames")
        state = _wait(page, f"s.frames >= {frames + 2}", "two frames drawn while holding", errors)
        tick, shown = state["shownTick"], state["shownHash"]
        image = _canvas_srgb(page, tmp_path / "canvas.png")
        page.screenshot(path=str(tmp_path / "page.png"))       # with the HUD, for people
        if os.environ.get("FLATCLOUD_BROWSER_SHOTS"):
            shutil.copy(tmp_path / "page.png", Path(os.environ["FLATCLOUD_BROWSER_SHOTS"]) / f"page-{mode}-{normalisation}.png")
        assert state["hashOk"] is True and state["mismatches"] == 0 and state["codec"] == "CODEC_ATLAS"
        assert not state["error"], state["error"]
        assert state["decoder"] == "worker"         # decoded off the main thread, under the page's CSP
        skipped = state["stats"]["last"]
        # the same tick drawn without skipping what is empty (#skip=0's path): the same picture, more work
        page.evaluate("() => { window.flatcloud.skip = false; }")
        frames = page.evaluate("() => window.flatcloud.frames")
        whole = _wait(page, f"s.frames >= {frames + 2}", "two frames drawn without skipping", errors)
        unskipped = _canvas_srgb(page, tmp_path / "canvas-whole.png")
        assert whole["shownTick"] == tick
    finally:
        server.terminate()
        server.wait(timeout=30)
    atlas = offline_atlases(scene, tick)[tick]
    assert shown == _hash(atlas), f"the page's replica at tick {tick} is not the simulated atlas"
    assert state["hashes"][str(tick)] == shown
    full = whole["stats"]["last"]
    diff = float(np.abs(image - unskipped).max())
    print(f"{mode}: skipping drew {skipped['viewQuads']} view quads, gathered {skipped.get('gatherVoxels')} voxels over "
          f"{skipped.get('lightSlices')} slices; whole: {full['viewQuads']}, {full.get('gatherVoxels')}, {full.get('lightSlices')}; "
          f"max difference {diff:.4f}")
    # the same picture but for rounding, and single pixels where the near plane cuts a slice: the clipped
    # edge of a small quad and of the whole slice are one line computed twice (seen once: 1 pixel, 0.043)
    where = np.argwhere(np.abs(image - unskipped).max(axis=-1) > 2 / 255)
    assert len(where) <= 0.001 * image.shape[0] * image.shape[1], \
        f"skipping what is empty changed {len(where)} pixels, by up to {diff:.4f}, at {where[:20].tolist()} of {image.shape}"
    assert float(np.abs(image - unskipped).mean()) < 0.5 / 255
    if mode != "unlit":
        assert skipped["gatherVoxels"] < full["gatherVoxels"] and skipped["lightSlices"] <= full["lightSlices"]

    ref = _render(tmp_path, scene_file, tick, mode, normalisation)
    assert image.shape == ref.shape
    cloud = np.abs(ref - ref[0, 0]).max(axis=-1) > 0.02
    assert cloud.mean() > 0.05, "the reference picture shows little cloud: the test would prove little"
    rmse = float(np.sqrt(np.mean((image - ref)[cloud] ** 2)))
    # the comparison can tell the settings apart: the neighbouring setting's picture is further off
    if mode in ("unlit", "shadows"):          # no gather: the normalisation changes nothing there
        other = ("forward", normalisation)
    else:
        other = (mode, "paper" if normalisation == "normalised" else "normalised")
    rmse_other = float(np.sqrt(np.mean((image - _render(tmp_path, scene_file, tick, *other))[cloud] ** 2)))
    print(f"page vs flatcloud render, {mode}/{normalisation} at tick {tick}: RMSE {rmse:.4f} over the cloud's pixels "
          f"({cloud.mean():.0%} of the image; against {'/'.join(other)}: {rmse_other:.4f})")
    assert rmse_other > rmse
    assert rmse <= MAX_RMSE


def test_wrong_token_shows_a_message_and_no_weather(tmp_path, browser, scene_file):
    tokens = tmp_path / "tokens.toml"
    tokens.write_text('viewer = ["the-right-token-0123456789"]\n')
    server, (port,) = start_daemon(tmp_path, "--port", "0", "--token-file", str(tokens), str(scene_file))
    try:
        page, errors = _open(browser, f"http://127.0.0.1:{port}/#token=a-wrong-token-0123456789")
        state = _wait(page, "s.status === 'refused'", "the refusal shown", errors)
        assert "token" in state["message"]
        assert "token" not in page.evaluate("() => location.href")      # read once, then out of the address bar
        assert page.is_visible("#message") and page.is_visible("#token-form")
        assert "refused the token" in page.inner_text("#message-text")
        assert state["shownTick"] is None and state["tick"] is None and not state["hashes"]
        time.sleep(1.0)                       # a refused token is final: no reconnect storm
        assert page.evaluate("() => window.flatcloud.tick") is None
        page.fill("#token-input", "the-right-token-0123456789")     # the prompt: the right one lets the weather in
        page.click("#token-form button")
        state = _wait(page, "s.shownTick !== null && s.hashOk === true", "the weather after the right token", errors)
        assert "the-right-token" not in page.evaluate("() => location.href")    # the prompt's token is never in a URL
        assert not page.is_visible("#message")
    finally:
        server.terminate()
        server.wait(timeout=30)


def test_page_resyncs_after_a_server_restart(tmp_path, browser, scene_file):
    server, (port,) = start_daemon(tmp_path, "--port", "0", str(scene_file))
    try:
        page, errors = _open(browser, f"http://127.0.0.1:{port}/")
        first = _wait(page, "s.shownTick !== null && s.hashOk === true", "the first replica", errors)
        server.terminate()
        server.wait(timeout=30)
        _wait(page, "s.status === 'down'", "a message that the server is down", errors)
        assert "reconnecting" in page.inner_text("#message-text")
        server, _ = start_daemon(tmp_path, "--port", str(port), str(scene_file))
        state = _wait(page, f"s.epoch !== {first['epoch']} && s.status === 'ok' && s.hashOk === true && s.shownTick !== null",
                      "a resync with the restarted server", errors)
        assert state["counts"]["connects"] >= 2 and state["mismatches"] == 0
    finally:
        server.terminate()
        server.wait(timeout=30)


def test_page_over_tls(tmp_path, browser, scene_file):
    """With --tls-cert the page is https:// and it opens wss:// back to the same port (decoding on the main
    thread here, #worker=0: the path where no worker starts, checked by the same hashes)."""
    key, cert = tmp_path / "key.pem", tmp_path / "cert.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(cert), "-days", "1",
                    "-subj", "/CN=127.0.0.1", "-addext", "subjectAltName=IP:127.0.0.1"], check=True, capture_output=True)
    server, (port,) = start_daemon(tmp_path, "--port", "0", "--tls-cert", str(cert), "--tls-key", str(key), str(scene_file))
    context = browser.new_context(ignore_https_errors=True, viewport={"width": SIZE[0], "height": SIZE[1]})
    try:
        page = context.new_page()
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(f"https://127.0.0.1:{port}/#worker=0")
        state = _wait(page, "s.shownTick !== null && s.hashOk === true", "the weather over TLS", errors)
        assert page.evaluate("() => location.protocol") == "https:" and state["mismatches"] == 0
        assert state["decoder"] == "main thread" and not state["error"], state["error"]
    finally:
        context.close()
        server.terminate()
        server.wait(timeout=30)


def _control(port: int, token_file: Path, change: str) -> str:
    done = subprocess.run([sys.executable, "-m", "flatcloud", "control", f"ws://127.0.0.1:{port}", change, "--token-file", str(token_file)],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, f"control {change}: {done.stdout}{done.stderr}"
    return done.stdout


def test_page_cell_codec_replica_picture_and_scene_updates(tmp_path, browser, scene_file):
    """With the cell codec the page rebuilds the atlas itself (its integer smoothing in JS): its hash at its
    tick is the simulated atlas's, its picture is ``flatcloud render``'s, and admin changes mid-stream (the
    wind, then the effects without smoothing: a history restart) keep every frame's hash right, no keyframe asked."""
    scene = parse_scene(scene_file.read_text(), str(scene_file))
    tokens, admin = tmp_path / "tokens.toml", tmp_path / "admin.txt"
    tokens.write_text('viewer = ["viewer-token-0123456789abcdef"]\nadmin = ["admin-token-0123456789abcdef"]\n')
    admin.write_text("admin-token-0123456789abcdef\n")
    server, (port,) = start_daemon(tmp_path, "--port", "0", "--token-file", str(tokens), str(scene_file))
    try:
        page, errors = _open(browser, f"http://127.0.0.1:{port}/#token=viewer-token-0123456789abcdef&camera={CAMERA}&codec=cells")
        _wait(page, "s.shownTick !== null && s.shownTick >= 3 && s.frames > 2", "a shown cell replica at tick 3 or later", errors)
        page.evaluate("() => { window.flatcloud.hold = true; }")
        frames = page.evaluate("() => window.flatcloud.frames")
        state = _wait(page, f"s.frames >= {frames + 2}", "two frames drawn while holding", errors)
        tick, shown = state["shownTick"], state["shownHash"]
        image = _canvas_srgb(page, tmp_path / "canvas-cells.png")
        assert state["codec"] == "CODEC_CELLS" and state["hashOk"] is True and state["mismatches"] == 0, state
        assert state["decoder"] == "worker", state["decoder"]
        assert state["hashes"][str(tick)] == shown and not state["error"]

        page.evaluate("() => { window.flatcloud.hold = false; }")
        _control(port, admin, '{"wind": [1, 0.5, -0.25]}')
        _control(port, admin, '{"effects": ["growth", "extinction", "supply", "wind"]}')
        after = _wait(page, "s.sceneUpdates >= 2", "the two scene updates", errors)["tick"]
        state = _wait(page, f"s.shownTick !== null && s.shownTick >= {after + 3} && s.hashOk === true",
                      "cell frames shown after the scene updates", errors)
        counts = state["counts"]
        assert state["mismatches"] == 0 and counts["keyframes"] == 1 and counts["refusedFrames"] == 0, counts
        assert counts["deltas"] >= after + 3 - tick, counts
    finally:
        server.terminate()
        server.wait(timeout=30)
    assert shown == _hash(offline_atlases(scene, tick)[tick]), f"the page's cell replica at tick {tick} is not the simulated atlas"
    ref = _render(tmp_path, scene_file, tick, "forward", "normalised")
    cloud = np.abs(ref - ref[0, 0]).max(axis=-1) > 0.02
    assert cloud.mean() > 0.05, "the reference picture shows little cloud: the test would prove little"
    rmse = float(np.sqrt(np.mean((image - ref)[cloud] ** 2)))
    print(f"page (cell codec) vs flatcloud render at tick {tick}: RMSE {rmse:.4f} over the cloud's pixels")
    assert rmse <= MAX_RMSE


class _VectorServer:
    """A stand-in server on one port (the page by HTTP, the stream by WebSocket) that plays proto/vectors' 8-bit
    cell stream: Welcome, the keyframe at 7, then on request a SceneUpdate with another light or a delta with a
    wrong hash; it answers a KeyframeRequest with the keyframe again.  The daemon's light is fixed for its run."""

    def __init__(self) -> None:
        import asyncio
        import json
        import threading

        from flatcloud.proto import messages

        vectors = json.loads((ROOT / "proto" / "vectors" / "frames.json").read_text())
        self.hex = {f["name"]: bytes.fromhex(f["hex"]) for f in vectors["frames"]}
        self.welcome = messages.decode(self.hex["welcome_cells_8bit"])
        self.m, self.asyncio = messages, asyncio
        self.loop = asyncio.new_event_loop()
        self.outbox: asyncio.Queue | None = None
        self.received: list = []
        self.port: int | None = None
        started = threading.Event()
        self.thread = threading.Thread(target=self._run, args=(started,), daemon=True)
        self.thread.start()
        assert started.wait(30), "the vector server did not start"

    def _run(self, started) -> None:
        from websockets.asyncio.server import serve

        async def handler(ws):
            self.outbox = self.asyncio.Queue()
            self.received.append(self.m.decode(await ws.recv()))          # Hello
            await ws.send(self.hex["welcome_cells_8bit"])
            await ws.send(self.hex["cell_keyframe_8bit"])

            async def answer():
                async for data in ws:
                    msg = self.m.decode(data)
                    self.received.append(msg)
                    if isinstance(msg, self.m.KeyframeRequest):
                        await ws.send(self.hex["cell_keyframe_8bit"])
            reader = self.asyncio.ensure_future(answer())
            while not reader.done():
                await ws.send(await self.outbox.get())

        async def main():
            async with serve(handler, "127.0.0.1", 0, process_request=page_module.PageServer(), compression=None) as srv:
                self.port = srv.sockets[0].getsockname()[1]
                started.set()
                await self.asyncio.Future()
        self.loop.run_until_complete(main())

    def send(self, msg) -> None:
        data = self.m.encode(msg)
        self.loop.call_soon_threadsafe(lambda: self.outbox.put_nowait(data))


def test_page_follows_scene_update_light_and_never_shows_a_failed_replica(tmp_path, built_page, browser):
    """A SceneUpdate with another light relights the picture (the fragment sets none); a cell delta whose hash
    is wrong is never shown: the page asks for a keyframe and shows the weather again once it comes."""
    from dataclasses import replace

    from flatcloud.proto import messages

    srv = _VectorServer()
    page, errors = _open(browser, f"http://127.0.0.1:{srv.port}/#camera=orbit:-60,20")
    _wait(page, "s.shownTick === 7 && s.hashOk === true && s.frames > 2", "the vectors' keyframe shown", errors)
    hello = srv.received[0]
    assert tuple(hello.codecs) == (messages.Codec.CELLS, messages.Codec.ATLAS)
    first = _canvas_srgb(page, tmp_path / "light-before.png")
    scene = srv.welcome.scene
    light = messages.Light((-0.8, 0.0, -0.6), 0.5, 3.0)
    srv.send(messages.SceneUpdate(8, replace(scene, light=light)))
    frames = page.evaluate("() => window.flatcloud.frames")
    state = _wait(page, f"s.sceneUpdates === 1 && s.frames >= {frames + 2}", "frames drawn after the scene update", errors)
    assert state["light"]["albedo"] == pytest.approx(0.5) and state["light"]["extinction"] == pytest.approx(3.0)
    second = _canvas_srgb(page, tmp_path / "light-after.png")
    change = float(np.abs(second - first).mean())
    assert change > 0.01, f"the light change left the picture as it was (mean change {change:.4f})"

    delta = messages.decode(srv.hex["cell_delta_8bit"])
    srv.send(replace(delta, atlas_hash=bytes(16)))
    state = _wait(page, "s.mismatches === 1 && s.counts.keyframes === 2 && s.hashOk === true",
                  "the failed delta refused and the keyframe asked for again", errors)
    assert state["shownTick"] == 7 and 8 not in [int(t) for t in state["hashes"]]
    assert any(isinstance(x, messages.KeyframeRequest) for x in srv.received)
    page.close()


def test_page_relights_latest_only_when_the_gate_opens(tmp_path, browser, scene_file):
    """With light passes at most once a second (``#relight_ms=1000``; the ticks come at 4 Hz), ticks
    wait and the newest is lit: the tick shown is always the one the lit atlas was computed from, the
    view pass redraws between light passes, the HUD says how often it relit, and the held replica is
    still the simulated atlas.  ``#relight=0`` lights every tick; a bad ratio is refused by name."""
    scene = parse_scene(scene_file.read_text(), str(scene_file))
    server, (port,) = start_daemon(tmp_path, "--port", "0", str(scene_file))
    try:
        page, errors = _open(browser, f"http://127.0.0.1:{port}/#camera={CAMERA}&codec=atlas&relight_ms=1000")
        state = _wait(page, "s.shownTick !== null && s.relight !== null && s.relight.deferred > 0",
                      "a tick held back by the relight gate", errors)
        first = state
        samples = []
        deadline = time.monotonic() + 6.0
        while time.monotonic() < deadline:
            samples.append(page.evaluate("() => { const s = window.flatcloud; return [s.shownTick, s.litTick, s.tick, s.frames]; }"))
            time.sleep(0.1)
        state = page.evaluate("() => ({...window.flatcloud, decodeMs: null})")
        assert not state["error"], state["error"]
        stale = [s for s in samples if s[0] != s[1]]
        assert not stale, f"a tick was shown on the lit atlas of another: (shown, lit, received, frames) {stale[:5]}"
        ticks = state["counts"]["deltas"] - first["counts"]["deltas"]
        passes = state["relight"]["passes"] - first["relight"]["passes"]
        frames = state["frames"] - first["frames"]
        assert ticks >= 8, f"only {ticks} ticks came in 6 s: the test would prove little"
        assert 0 < passes <= ticks / 2, f"{passes} light passes for {ticks} new ticks at most once a second"
        assert frames > 2 * passes, f"{frames} frames for {passes} light passes: the view pass did not redraw between them"
        assert len({s[0] for s in samples}) >= 2, "the shown tick never moved on"
        assert "relit" in page.inner_text("#hud")
        page.evaluate("() => { window.flatcloud.hold = true; }")
        held = page.evaluate("() => window.flatcloud.frames")
        state = _wait(page, f"s.frames >= {held + 2}", "two frames drawn while holding", errors)
        tick, shown = state["shownTick"], state["shownHash"]
        assert state["litTick"] == tick
        page.close()

        every, errors = _open(browser, f"http://127.0.0.1:{port}/#camera={CAMERA}&codec=atlas&relight=0&profile=1")
        state = _wait(every, "s.relight !== null && s.relight.passes >= 4", "four light passes at ratio 0", errors)
        assert state["relight"]["deferred"] == 0 and state["relight"]["ratio"] == 0
        assert "every tick" in every.inner_text("#hud")
        # #profile=1: each frame's ms by part; a lit frame spent some in the light pass, and the parts fit in the frame
        lit = [f for f in state["profile"] if f["lit"]]
        assert lit, "no lit frame profiled"
        for f in lit:
            assert f["light"] > 0 and f["view"] > 0
            assert sum(f[k] for k in ("upload", "maxima", "plan", "light", "viewPlan", "view")) <= f["frame"] + 1e-6
        every.close()

        bad, errors = _open(browser, f"http://127.0.0.1:{port}/#camera={CAMERA}&codec=atlas&relight=-2")
        state = _wait(bad, "s.error !== null && s.shownTick !== null", "the bad ratio refused", errors)
        assert "relight ratio must be a number >= 0, got -2" in state["error"]
        bad.close()
    finally:
        server.terminate()
        server.wait(timeout=30)
    assert shown == _hash(offline_atlases(scene, tick)[tick]), f"the page's replica at tick {tick} is not the simulated atlas"


def test_page_plays_a_recording_opened_in_it(tmp_path, browser):
    """A recording chosen in the page (the built-in one) plays in place of the stream, every hash the offline run's;
    the page here comes from a replay, so nothing in this test needs OpenCL but the truth."""
    from flatcloud.core.ports import wait_for_port_file
    from flatcloud.server.sim.scene import default_scene
    from flatcloud.testing.daemon import builtin_recording

    truth = offline_atlases(default_scene(), 200)
    port_file = tmp_path / "port"
    proc = subprocess.Popen([sys.executable, "-m", "flatcloud", "replay", "--port", "0", "--port-file", str(port_file), "--loop"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        port = wait_for_port_file(port_file, proc, 60)[0]
        page, errors = _open(browser, f"http://127.0.0.1:{port}/")
        _wait(page, "s.tick !== null && s.hashOk", "the replay's stream", errors)
        page.set_input_files("#recording-input", str(builtin_recording()))
        state = _wait(page, "s.recording === 'default.mcap' && s.tick >= 60 && s.hashOk", "ticks of the recording", errors)
        played = {int(t): h for t, h in state["hashes"].items()}
        assert state["mismatches"] == 0 and len(played) >= 5
        for tick, h in played.items():
            assert h == _hash(truth[tick]), f"tick {tick}"
        bad = tmp_path / "not-a-recording.mcap"
        bad.write_bytes(b"plain text, not MCAP")
        page.set_input_files("#recording-input", str(bad))
        state = _wait(page, "s.error !== null", "the refusal of a file that is not a recording", errors)
        assert "cannot play not-a-recording.mcap" in state["error"] and state["recording"] == "default.mcap"   # the last plays on
        page.wait_for_function("() => document.getElementById('hud').innerText.includes('cannot play not-a-recording.mcap')",
                               timeout=PAGE_TIMEOUT_S * 1000)                               # and the HUD says so
        page.close()
    finally:
        proc.terminate()
        proc.wait(timeout=30)
