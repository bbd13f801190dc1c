"""setuptools' build_py with the browser page: a wheel carries ``client/web/dist``, or its build stops and says why.

``flatcloud serve`` answers ``GET /`` with the page (server/serve/page.py), which is package data built from
client/web by esbuild.  A wheel built without it would give a daemon whose page answers 503, so a (non-editable)
build builds the page first when it is missing (``npm ci``, then ``node build.mjs``: what ``make web`` runs) and
fails with the reason when it cannot.  Editable installs serve the tree's own ``client/web/dist`` (``make web``).
Only the standard library and setuptools here: this runs in pip's isolated build environment.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

from setuptools.command.build_py import build_py

WEB = Path(__file__).resolve().parents[1] / "client" / "web"
INDEX = WEB / "dist" / "index.html"


class PageMissing(RuntimeError):
    pass


def build_page(web: Path = WEB) -> Path:
    """``web``/dist/index.html, built with node and npm if it is not there; PageMissing says what is missing."""
    index = web / "dist" / "index.html"
    if index.is_file():
        return index
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        raise PageMissing(f"the browser page ({index}) is not built and {'node' if node is None else 'npm'} is not on PATH: "
                          "install Node.js 20+ with npm, or build the page first (make web)")
    if not (web / "node_modules" / ".package-lock.json").is_file():
        subprocess.run([npm, "ci", "--no-audit", "--no-fund", "--ignore-scripts"], cwd=web, check=True)
    subprocess.run([node, "build.mjs"], cwd=web, check=True)
    if not index.is_file():
        raise PageMissing(f"node build.mjs ran but wrote no {index}")
    return index


class BuildPy(build_py):
    def run(self) -> None:
        if not getattr(self, "editable_mode", False):
            build_page()
        super().run()
