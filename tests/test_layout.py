"""The folder tells the architecture: these rules are checked, not just written down."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def imports(folder: str) -> dict[str, set[str]]:
    found = {}
    for path in (ROOT / folder).rglob("*.py"):
        names = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module:
                names.add(node.module)
        found[str(path.relative_to(ROOT))] = names
    return found


def test_client_never_imports_server():
    bad = {f: sorted(n for n in names if n.startswith("flatcloud.server")) for f, names in imports("client").items()}
    assert not any(bad.values()), bad


def test_proto_is_sans_io():
    io = ("socket", "asyncio", "websockets", "flatcloud.server", "flatcloud.client", "pyopencl", "threading")
    bad = {f: sorted(n for n in names if n.split(".")[0] in io or n.startswith(io)) for f, names in imports("proto").items()}
    assert not any(bad.values()), bad


def test_kernels_hold_only_device_code():
    files = {p.name for p in (ROOT / "kernels").iterdir() if p.is_file()}
    assert {f for f in files if not f.endswith((".cl", ".h", ".glsl"))} == {"__init__.py"}
    body = ast.parse((ROOT / "kernels" / "__init__.py").read_text()).body
    assert len(body) == 1 and isinstance(body[0], ast.Expr)      # a docstring and nothing else
