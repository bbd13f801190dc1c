"""The wheel as a user (or the Docker image) installs it, not editable: every module imports and the page is served.

The wheel is built from this tree with pip (its build isolation fetches setuptools as a user's would) and installed,
without its dependencies, into a fresh venv that sees this venv's third-party packages through a ``.pth`` line (a
path line only: this venv's editable finder is not loaded).  Everything runs from a folder outside the repository,
so nothing can come from the tree.
"""

from __future__ import annotations

import json
import site
import subprocess
import sys
import zipfile

import pytest

from helpers import ROOT

pytestmark = pytest.mark.slow

PROBE = r'''
import importlib, json, pkgutil, sys, urllib.request
import flatcloud
names, failed = [], {}
for info in pkgutil.walk_packages(flatcloud.__path__, "flatcloud."):
    if info.name == "flatcloud._build_page" or info.name.endswith(".__main__"):   # the build step (pip's build
        continue                                                                    # environment); python -m's entry
    names.append(info.name)
    try:
        importlib.import_module(info.name)
    except Exception as exc:                        # noqa: BLE001 (the test reports every failure)
        failed[info.name] = f"{type(exc).__name__}: {exc}"

import asyncio
from websockets.asyncio.server import serve
from flatcloud.server.serve.page import PageServer

async def page():
    async with serve(lambda ws: ws.close(), "127.0.0.1", 0, process_request=PageServer()) as server:
        port = server.sockets[0].getsockname()[1]
        def get():
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10) as r:
                return r.status, r.read().decode()
        return await asyncio.to_thread(get)

status, body = asyncio.run(page())
print(json.dumps({"file": flatcloud.__file__, "modules": names, "failed": failed, "status": status, "body": body[:2000]}))
'''


def test_the_wheel_carries_the_page_and_every_module_imports_outside_the_tree(tmp_path):
    wheels = tmp_path / "wheels"
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "-w", str(wheels), str(ROOT)],
                           capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert built.returncode == 0, built.stderr[-3000:]
    (wheel,) = wheels.glob("flatcloud-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {"flatcloud/client/web/dist/index.html", "flatcloud/kernels/cl/automaton.cl", "flatcloud/kernels/glsl/smoothing.glsl",
            "flatcloud/proto/vectors/frames.json", "flatcloud/server/scenes/default.toml", "flatcloud/server/serve/core.py"} <= names

    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    installed = subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "--quiet", "--no-deps",
                                str(wheel)], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert installed.returncode == 0, installed.stderr[-3000:]
    purelib = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             capture_output=True, text=True, check=True).stdout.strip()
    (venv / purelib.split(str(venv) + "/", 1)[1] / "third_party.pth").write_text("\n".join(site.getsitepackages()) + "\n")

    probe = subprocess.run([str(python), "-c", PROBE], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert probe.returncode == 0, probe.stderr[-3000:]
    result = json.loads(probe.stdout.splitlines()[-1])
    assert result["file"].startswith(str(venv)), result["file"]          # the wheel's, not the tree's
    assert not result["failed"], result["failed"]
    expected = {"flatcloud.server.serve.core", "flatcloud.server.fanout.relay_core", "flatcloud.client.reference.truth",
                "flatcloud.core.errors", "flatcloud.testing.nats", "flatcloud.commands.serve"}
    assert expected <= set(result["modules"])
    assert result["status"] == 200 and "<html" in result["body"].lower()


def test_a_build_without_the_page_and_without_node_stops_and_says_why(tmp_path, monkeypatch):
    from flatcloud import _build_page

    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    with pytest.raises(_build_page.PageMissing, match="is not built and node is not on PATH: install Node.js"):
        _build_page.build_page(tmp_path / "web")
    (tmp_path / "web" / "dist").mkdir(parents=True)
    (tmp_path / "web" / "dist" / "index.html").write_text("<html></html>")
    assert _build_page.build_page(tmp_path / "web") == tmp_path / "web" / "dist" / "index.html"   # built: nothing to run
