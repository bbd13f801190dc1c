"""Tokens, admin-only weather changes over the protocol, TLS."""

from __future__ import annotations

import asyncio
import subprocess
import sys

import pytest

from flatcloud.commands import main
from flatcloud.client.control import ChangeRefused, WeatherControl
from flatcloud.server.serve.access import AccessError, Tokens
from flatcloud.server.serve.service import WeatherService
from helpers import small_scene, start_daemon, wait_for

VIEWER, ADMIN = "viewer-token-0123456789", "admin-token-abcdefghijkl"


@pytest.mark.parametrize("text, what", [
    ('viewer = ["short"]', "shorter than 16"),
    (f'viewer = ["{VIEWER}"]\nadmin = ["{VIEWER}"]', "both a viewer and an admin"),
    ("viewer = 3", "list of strings"),
    ("guests = []", "unknown key"),
    ("", "no tokens at all"),
    ("viewer = [", "not a readable TOML"),
])
def test_token_file_mistakes(tmp_path, text, what):
    p = tmp_path / "tokens.toml"
    p.write_text(text)
    with pytest.raises(AccessError, match=what):
        Tokens.load(p)


def test_token_checks():
    t = Tokens.of(viewer=[VIEWER], admin=[ADMIN])
    assert t.may_view(VIEWER) and t.may_view(ADMIN) and not t.may_view("guess") and not t.may_view("")
    assert t.may_change(ADMIN) and not t.may_change(VIEWER)
    assert not Tokens.of(viewer=[VIEWER]).may_change("")


def test_admin_changes_over_the_protocol_and_viewers_cannot():
    async def main():
        tokens = Tokens.of(viewer=[VIEWER], admin=[ADMIN])
        async with WeatherService(small_scene(), port=0, tokens=tokens) as svc:
            async with WeatherControl(svc.url, ADMIN) as admin:
                r = await admin.change({"add_ellipsoid": {"center": [5, 5, 3], "radii": [3, 3, 2], "p_ext": 0, "p_hum": 0.5, "p_act": 0.1}})
                await admin.change({"wind": [0, 2]})
                with pytest.raises(ChangeRefused, match=r"move_ellipsoid.center\[0\]: 500 is out of range; .* inside the grid: 0..31"):
                    await admin.change({"move_ellipsoid": {"id": r.ellipsoid_id, "center": [500, 5, 3]}})
                with pytest.raises(ChangeRefused, match="unknown change 'rain'"):
                    await admin.change({"rain": 1})
                with pytest.raises(ChangeRefused, match="wind: '12' is not a number; wind is a number or a list of 1..12 numbers"):
                    await admin.change({"wind": "12"})
                await admin.change({"remove_ellipsoid": {"id": r.ellipsoid_id}})
            async with WeatherControl(svc.url, VIEWER) as viewer:
                with pytest.raises(ChangeRefused, match="wrong admin token"):
                    await viewer.change({"wind": [5]})
            await wait_for(lambda: svc.scene.changes == 3)       # add, wind, remove: all applied by a tick
            return r, svc.scene

    result, scene = asyncio.run(main())
    assert result.ok and result.ellipsoid_id == 1 and scene.wind == (0.0, 2.0)
    assert len(scene.ellipsoids) == 1             # added, then removed again


def test_changes_are_disabled_without_admin_tokens():
    async def main():
        async with WeatherService(small_scene(), port=0) as svc:
            async with WeatherControl(svc.url, "") as c:
                with pytest.raises(ChangeRefused, match="disabled"):
                    await c.change({"wind": [1]})

    asyncio.run(main())


def test_serve_with_token_file_and_tls(tmp_path):
    key, cert = tmp_path / "key.pem", tmp_path / "cert.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(cert), "-days", "1",
                    "-subj", "/CN=localhost", "-addext", "subjectAltName=IP:127.0.0.1,DNS:localhost"], check=True, capture_output=True)
    tokens = tmp_path / "tokens.toml"
    tokens.write_text(f'viewer = ["{VIEWER}"]\nadmin = ["{ADMIN}"]\n')
    admin_file = tmp_path / "admin.txt"
    admin_file.write_text(ADMIN + "\n")
    server, (port,) = start_daemon(tmp_path, "--port", "0", "--token-file", str(tokens), "--tls-cert", str(cert), "--tls-key", str(key))
    try:
        url = f"wss://127.0.0.1:{port}"
        env = {"SSL_CERT_FILE": str(cert), "PATH": "/usr/bin:/bin"}
        run = lambda *a: subprocess.run([sys.executable, "-m", "flatcloud", *a], capture_output=True, text=True, timeout=60,  # noqa: E731
                                        env=env)
        ok = run("watch", url, "--ticks", "3", "--token", VIEWER, "--no-reconnect", "--quiet")
        bad = run("watch", url, "--ticks", "3", "--token", "wrong-token-0000000000", "--no-reconnect")
        changed = run("control", url, '{"wind": [1, 2]}', "--token-file", str(admin_file))
        plain = run("watch", url.replace("wss", "ws"), "--ticks", "1", "--no-reconnect")
    finally:
        server.terminate()
        server.wait(timeout=30)
    assert ok.returncode == 0 and "valid" in ok.stdout, ok.stderr
    assert bad.returncode == 3 and "UNAUTHORIZED" in bad.stderr
    assert changed.returncode == 0 and "applied from tick" in changed.stdout, changed.stderr
    assert plain.returncode != 0                  # no plain-text WebSocket on a TLS port


def test_serve_refuses_bad_access_settings(tmp_path, capsys):
    bad = tmp_path / "tokens.toml"
    bad.write_text('viewer = ["short"]')
    assert main(["serve", "--port", "0", "--token-file", str(bad)]) == 2
    assert "shorter than 16" in capsys.readouterr().err
    assert main(["serve", "--port", "0", "--tls-cert", str(tmp_path / "c.pem")]) == 2
    assert "go together" in capsys.readouterr().err


def test_a_change_queued_while_a_tick_applies_the_last_one_is_not_lost():
    """The tick thread takes the pending scene a moment before it sets ``scene``; a change queued in that moment
    used to build on the old scene and undo the one being applied (seen as a flaky admin test in CI)."""
    async def main():
        async with WeatherService(small_scene(), port=0, max_ticks=0) as svc:
            await svc.finished.wait()
            svc.set_wind([0, 2])
            set_scene = svc.pipeline.set_scene

            def set_scene_while_a_change_comes(scene):
                svc.set_probabilities(p_hum=0.05)       # the event loop's change, in the tick thread's window
                set_scene(scene)
            svc.pipeline.set_scene = set_scene_while_a_change_comes
            await asyncio.to_thread(svc._advance)
            svc.pipeline.set_scene = set_scene
            await asyncio.to_thread(svc._advance)
            return svc.scene

    scene = asyncio.run(main())
    assert scene.wind == (0.0, 2.0) and scene.p_hum == 0.05
