"""Constants copied across languages by hand stay equal: the Python source of each beside its JavaScript and GLSL copies.

The page (client/web/src) and the GL shaders (kernels/*.glsl, client/web/src/glsl) cannot import Python, so each
keeps its own copy of a protocol limit or a renderer constant; this test reads the copies from the files and
fails when one drifts (issue 21: MAX_SMOOTHING_FRAMES, PROJECT_BIAS, BRICK and WIND_DENOMINATOR had no such tie).
"""

from __future__ import annotations

import ast
import operator
import re
from pathlib import Path

import pytest

from flatcloud.client import lighting, renderer
from flatcloud.proto import cells, limits, smoothing, wind
from flatcloud.proto import messages as m

ROOT = Path(__file__).resolve().parents[1]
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
    (m.MAX_CELL_STEPS, "cell_replica.js", "MAX_CELL_STEPS"),
    (cells.NO_JOB, "cells.js", "NO_JOB"),
    (cells.STREAM_CHUNK_VALUES, "cells.js", "STREAM_CHUNK_VALUES"),
    (smoothing.SLAB_CELLS, "smoothing.js", "SLAB_CELLS"),
    (wind.WIND_DENOMINATOR, "wind.js", "WIND_DENOMINATOR"),
    (renderer.BRICK, "skip.js", "BRICK"),
    (m.PROTOCOL_VERSION, "wire.js", "PROTOCOL_VERSION"),
]


@pytest.mark.parametrize("python, module, name", COPIES, ids=[f"{mod}:{name}" for _, mod, name in COPIES])
def test_the_pages_copy_equals_the_python_constant(python, module, name):
    assert js_const(WEB / module, name) == python, f"client/web/src/{module} {name} differs from the Python constant {python}"


@pytest.mark.parametrize("shader", ["kernels/light_gather.glsl", "client/web/src/glsl/light_gather_rtt.glsl"])
def test_the_shaders_projection_bias_is_the_lighting_models(shader):
    assert glsl_define(ROOT / shader, "PROJECT_BIAS") == lighting.PROJECT_BIAS


def test_a_drifted_copy_would_be_caught(tmp_path):
    copy = tmp_path / "x.js"
    copy.write_text("export const MAX_SMOOTHING_FRAMES = 2 ** 4 + 1;\n")
    assert js_const(copy, "MAX_SMOOTHING_FRAMES") != limits.MAX_SMOOTHING_FRAMES
    assert _value("(1.0 / 1024.0)") == lighting.PROJECT_BIAS and _value("1000000n") == 10**6 and _value("8 << 20") == 8 << 20
    with pytest.raises(ValueError, match="not a constant expression"):
        _value("Math.max(1, 2)")
