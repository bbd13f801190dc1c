"""The folders tell the architecture: these rules are checked, not just written down.

Stages sit in packages (server/sim → server/encode → server/serve → server/fanout; client, client/reference), on a
foundation (flatcloud/core, proto) and under the tools that drive them (flatcloud/commands, flatcloud/bench).  Each
package may import only the packages its row allows, no module imports itself back through others, no production
module imports a twin or a reference, and no module is a room that does several jobs (500 lines at most).
"""

from __future__ import annotations

import ast
import tomllib

from helpers import ROOT

PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
PACKAGE_DIRS = PYPROJECT["tool"]["setuptools"]["package-dir"]
#: the tools on top: they may import anything below them
TOP = {"flatcloud", "flatcloud.__main__", "flatcloud.demo", "flatcloud.copies", "flatcloud.commands", "flatcloud.bench"}

#: package -> the packages it may import (besides itself and the ``flatcloud`` root, which holds the version)
ALLOWED = {
    "flatcloud.core": set(),
    "flatcloud.proto": {"flatcloud.core"},
    "flatcloud.kernels": set(),
    "flatcloud.client": {"flatcloud.core", "flatcloud.proto"},
    "flatcloud.client.reference": {"flatcloud.core", "flatcloud.proto", "flatcloud.client"},
    "flatcloud.server.sim": {"flatcloud.core", "flatcloud.proto"},
    "flatcloud.server.encode": {"flatcloud.core", "flatcloud.proto"},
    "flatcloud.server.serve": {"flatcloud.core", "flatcloud.proto", "flatcloud.server.sim", "flatcloud.server.encode"},
    "flatcloud.server.fanout": {"flatcloud.core", "flatcloud.proto", "flatcloud.server.sim", "flatcloud.server.encode",
                                "flatcloud.server.serve"},
    # a replay serves a recording as the relay serves an origin, rebuilding the atlas as a viewer does
    "flatcloud.server.replay": {"flatcloud.core", "flatcloud.proto", "flatcloud.client", "flatcloud.recording", "flatcloud.server.sim",
                                "flatcloud.server.encode", "flatcloud.server.serve", "flatcloud.server.fanout"},
    "flatcloud.server": set(),          # the folder's __init__: a docstring
    # helpers for tests (ours and users'): they start daemons and viewers of every kind
    "flatcloud.testing": {"flatcloud.core", "flatcloud.proto", "flatcloud.client", "flatcloud.recording", "flatcloud.server.sim",
                          "flatcloud.server.serve", "flatcloud.server.replay"},
    "flatcloud.recording": {"flatcloud.core", "flatcloud.proto", "flatcloud.client"},   # the recorder is a viewer
    "flatcloud._build_page": set(),      # setuptools' build step: the standard library and setuptools only
}
STAGES = sorted(ALLOWED, key=len, reverse=True)
#: what production code must not import: the twins and references it is tested against
REFERENCES = ("flatcloud.server.sim.twin", "flatcloud.client.reference")
MAX_LINES = 500


def modules() -> dict:
    """Every module of the wheel: dotted name -> path (the package-dir mapping of pyproject.toml)."""
    out = {}
    for package, folder in PACKAGE_DIRS.items():
        base = ROOT / folder
        for path in base.rglob("*.py"):
            rel = path.relative_to(base).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            if "__pycache__" in path.parts or path.name.endswith("_pb2.py"):
                continue
            if package == "flatcloud" and parts and parts[0] in ("server", "client", "proto", "kernels"):
                continue                # links of an old layout, if any: those packages are mapped on their own
            out[".".join([package, *parts])] = path
    return out


MODULES = modules()


def imports(path) -> set[str]:
    """The flatcloud modules ``path`` imports at run time, at any depth (``if TYPE_CHECKING:`` blocks aside)."""
    found: set[str] = set()

    class Visitor(ast.NodeVisitor):
        def visit_If(self, node: ast.If) -> None:
            if not (isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING"):
                self.generic_visit(node)

        def visit_Import(self, node: ast.Import) -> None:
            found.update(a.name for a in node.names)

        def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
            if node.module:
                found.add(node.module)
                found.update(f"{node.module}.{a.name}" for a in node.names)

    Visitor().visit(ast.parse(path.read_text()))
    return {name for name in found if name in MODULES}


GRAPH = {name: imports(path) - {name} for name, path in MODULES.items()}


def stage(module: str) -> str:
    for p in STAGES:
        if module == p or module.startswith(p + "."):
            return p
    return module


def test_every_package_is_in_the_wheel():
    listed = set(PYPROJECT["tool"]["setuptools"]["packages"])
    found = {name for name, path in MODULES.items() if path.name == "__init__.py"}
    assert found == listed, f"add to pyproject's packages: {sorted(found - listed)}; gone: {sorted(listed - found)}"


def test_each_stage_imports_only_what_its_row_allows():
    bad = []
    for module, deps in sorted(GRAPH.items()):
        here = stage(module)
        if here in TOP or module.split(".")[1:2] in (["commands"], ["bench"]):
            continue
        assert here in ALLOWED, f"{module}: a package without a row in ALLOWED"
        for dep in sorted(deps):
            there = stage(dep)
            if there not in (here, "flatcloud") and there not in ALLOWED[here]:
                bad.append(f"{module} imports {dep} ({here} may import {sorted(ALLOWED[here]) or 'nothing'})")
    assert not bad, "\n".join(bad)


def test_nothing_below_the_tools_imports_them():
    bad = [f"{a} imports {b}" for a, deps in GRAPH.items() for b in deps
           if stage(a) not in TOP and not a.startswith(("flatcloud.commands", "flatcloud.bench"))
           and b.startswith(("flatcloud.commands", "flatcloud.bench", "flatcloud.demo"))]
    assert not bad, bad


def test_no_module_imports_itself_back():
    """No cycles, at any depth: strongly connected components of the import graph are single modules (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    cycles = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(GRAPH[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in sorted(GRAPH):
        if v not in index:
            visit(v)
    assert not cycles, cycles


def test_no_production_module_imports_a_twin_or_a_reference():
    bad = [f"{a} imports {b}" for a, deps in GRAPH.items() for b in deps
           if b.startswith(REFERENCES) and not a.startswith(REFERENCES) and stage(a) not in TOP
           and not a.startswith(("flatcloud.commands", "flatcloud.bench"))]
    assert not bad, bad


def test_no_module_is_over_500_lines():
    long = {name: n for name, path in MODULES.items() if (n := len(path.read_text().splitlines())) > MAX_LINES}
    assert not long, long


def test_the_layout_check_can_fail():
    """The graph is real: the stages import what the architecture says, so a rule with a wrong row would fail."""
    assert "flatcloud.server.serve.core" in GRAPH["flatcloud.server.serve.service"]
    assert any(stage(d) == "flatcloud.server.serve" for d in GRAPH["flatcloud.server.fanout.relay"])
    assert stage("flatcloud.server.serve") not in ALLOWED["flatcloud.server.sim"]


def test_client_never_imports_server():
    bad = {m: sorted(d for d in deps if d.startswith("flatcloud.server")) for m, deps in GRAPH.items()
           if m.startswith("flatcloud.client")}
    assert not any(bad.values()), bad


def test_proto_is_sans_io():
    io = ("socket", "asyncio", "websockets", "pyopencl", "threading", "flatcloud.server", "flatcloud.client")
    bad = {}
    for name, path in MODULES.items():
        if not name.startswith("flatcloud.proto"):
            continue
        tree = ast.parse(path.read_text())
        names = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        names |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
        bad[name] = sorted(n for n in names if n.split(".")[0] in io or n.startswith(io))
    assert not any(bad.values()), bad


def test_kernels_hold_only_device_code():
    """kernels/cl: the OpenCL programs and their header; kernels/glsl: the GLSL programs; nothing else but a docstring."""
    kernels = ROOT / "kernels"
    files = {p.relative_to(kernels).as_posix() for p in kernels.rglob("*") if p.is_file() and "__pycache__" not in p.parts}
    assert files - {"__init__.py"} and all(f.startswith("cl/") and f.endswith((".cl", ".h")) or f.startswith("glsl/") and f.endswith(".glsl")
                                           for f in files - {"__init__.py"}), sorted(files)
    body = ast.parse((kernels / "__init__.py").read_text()).body
    assert len(body) == 1 and isinstance(body[0], ast.Expr)      # a docstring and nothing else
