"""Constants copied across languages stay equal: each JavaScript and GLSL copy is generated from its Python source.

The page (client/web/src) and the GL shaders (kernels/glsl, client/web/src/glsl) cannot import Python, so each
keeps its own copy of a protocol limit or a renderer constant, one line written by ``python -m flatcloud.copies``.
These tests fail when a copy drifts: the generator would change a file, or a copy's value (read from the file and
evaluated) differs from the Python constant.
"""

from __future__ import annotations

import ast
import operator
import re
from pathlib import Path

import pytest

from flatcloud import copies
from flatcloud.client import lighting, skip
from flatcloud.proto import cells, limits, smoothing, varint_streams, wind
from flatcloud.proto import messages
from helpers import ROOT

WEB = ROOT / "client" / "web" / "src"

_OPS = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul, ast.Div: operator.truediv, ast.Pow: operator.pow,
        ast.LShift: operator.lshift, ast.RShift: operator.rshift}


def _value(expr: str) -> float:
    """A constant expression as JS or GLSL write one (numbers, + - * / ** << >>, parentheses; a BigInt's n dropped)."""
    def ev(node):
        if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)):
            return node.value
        if isinstance(node, ast.BinOp) and type(node.op) in _OPS:
            return _OPS[type(node.op)](ev(node.left), ev(node.right))
        raise ValueError(f"not a constant expression: {expr!r}")
    return ev(ast.parse(re.sub(r"(\d)n\b", r"\1", expr.strip()), mode="eval").body)


def js_const(path: Path, name: str) -> float:
    found = re.findall(rf"^export const {name} = ([^;]+);", path.read_text(), re.M)
    assert len(found) == 1, f"{path.relative_to(ROOT)}: {len(found)} definitions of {name}"
    return _value(found[0])


def glsl_define(path: Path, name: str) -> float:
    found = re.findall(rf"^#define {name} (\([^)]*\)|\S+)", path.read_text(), re.M)
    assert len(found) == 1, f"{path.relative_to(ROOT)}: {len(found)} definitions of {name}"
    return _value(found[0])


COPIES = [
    (limits.MAX_GRID_CELLS, "cells.js", "MAX_GRID_CELLS"),
    (limits.MAX_SMOOTHING_FRAMES, "cells.js", "MAX_SMOOTHING_FRAMES"),
    (limits.MAX_SMOOTHING_SPREAD, "cells.js", "MAX_SMOOTHING_SPREAD"),
    (limits.MAX_SMOOTHING_RADIUS, "cell_replica.js", "MAX_SMOOTHING_RADIUS"),
    (limits.MAX_SMOOTHING_WEIGHT, "cell_replica.js", "MAX_SMOOTHING_WEIGHT"),
    (limits.MAX_STREAM_WINDOW_BYTES, "cells.js", "MAX_STREAM_WINDOW_BYTES"),
    (messages.MAX_CELL_STEPS, "cell_replica.js", "MAX_CELL_STEPS"),
    (cells.NO_JOB, "cells.js", "NO_JOB"),
    (varint_streams.STREAM_CHUNK_VALUES, "cells.js", "STREAM_CHUNK_VALUES"),
    (smoothing.SLAB_CELLS, "smoothing.js", "SLAB_CELLS"),
    (wind.WIND_DENOMINATOR, "wind.js", "WIND_DENOMINATOR"),
    (skip.BRICK, "skip.js", "BRICK"),
    (messages.PROTOCOL_VERSION, "wire.js", "PROTOCOL_VERSION"),
]


@pytest.mark.parametrize("python, module, name", COPIES, ids=[f"{mod}:{name}" for _, mod, name in COPIES])
def test_the_pages_copy_equals_the_python_constant(python, module, name):
    assert js_const(WEB / module, name) == python, f"client/web/src/{module} {name} differs from the Python constant {python}"


@pytest.mark.parametrize("shader", ["kernels/glsl/light_gather.glsl", "client/web/src/glsl/light_gather_rtt.glsl"])
def test_the_shaders_projection_bias_is_the_lighting_models(shader):
    assert glsl_define(ROOT / shader, "PROJECT_BIAS") == lighting.PROJECT_BIAS


def test_a_drifted_copy_would_be_caught(tmp_path):
    copy = tmp_path / "x.js"
    copy.write_text("export const MAX_SMOOTHING_FRAMES = 2 ** 4 + 1;\n")
    assert js_const(copy, "MAX_SMOOTHING_FRAMES") != limits.MAX_SMOOTHING_FRAMES
    assert _value("(1.0 / 1024.0)") == lighting.PROJECT_BIAS and _value("1000000n") == 10**6 and _value("8 << 20") == 8 << 20
    with pytest.raises(ValueError, match="not a constant expression"):
        _value("Math.max(1, 2)")


def test_every_copy_is_what_the_generator_writes():
    assert copies.drifted() == {}, "run python -m flatcloud.copies (then make web)"


def test_every_copy_checked_here_is_generated():
    generated = {(Path(c.target).name, c.name) for c in copies.COPIES}
    assert {(module, name) for _, module, name in COPIES} <= generated
    assert {c.target for c in copies.COPIES if c.name == "PROJECT_BIAS"} == {
        "kernels/glsl/light_gather.glsl", "client/web/src/glsl/light_gather_rtt.glsl"}


def test_the_generator_rewrites_a_drifted_copy_and_refuses_an_ambiguous_one(tmp_path):
    (tmp_path / "a.js").write_text("// x\nexport const BRICK = 4;\nconst other = 1;\n")
    (tmp_path / "b.glsl").write_text("#define PROJECT_BIAS (1.0 / 512.0)\n")
    table = [copies.Copy("flatcloud.client.skip", "BRICK", "a.js"), copies.Copy("flatcloud.client.lighting", "PROJECT_BIAS", "b.glsl")]
    out = copies.drifted(tmp_path, table)
    assert js_const_text(out["a.js"], "BRICK") == skip.BRICK and "const other = 1;" in out["a.js"]
    assert out["b.glsl"].startswith(f"#define PROJECT_BIAS ({lighting.PROJECT_BIAS!r})")
    (tmp_path / "a.js").write_text("export const BRICK = 2;\nexport const BRICK = 2;\n")
    with pytest.raises(ValueError, match="2 definitions of BRICK"):
        copies.drifted(tmp_path, table)


def js_const_text(text: str, name: str) -> float:
    found = re.findall(rf"^export const {name} = ([^;]+);", text, re.M)
    assert len(found) == 1
    return _value(found[0])
