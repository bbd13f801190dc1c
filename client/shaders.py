"""Loading GLSL from ``kernels/``: one file per program, stages in ``#if defined X_SHADER``
blocks, ``#include "file"`` resolved from the same folder, tunables as ``#define``s."""

from __future__ import annotations

import functools
import re
from importlib import resources

GLSL_VERSION = "#version 430 core"
_INCLUDE = re.compile(r'^\s*#include\s+"([^"]+)"\s*$', re.MULTILINE)


@functools.cache
def _text(name: str) -> str:
    return resources.files("flatcloud.kernels").joinpath("glsl", name).read_text()


def _expand(text: str, seen: tuple[str, ...] = ()) -> str:
    def include(match: re.Match) -> str:
        name = match.group(1)
        if name in seen:
            raise ValueError(f"recursive #include of {name}")
        return _expand(_text(name), seen + (name,))
    return _INCLUDE.sub(include, text)


def source(name: str, stage: str, defines: dict[str, object] | None = None) -> str:
    """GLSL for one stage (VERTEX, FRAGMENT or COMPUTE) of ``kernels/name``."""
    lines = [GLSL_VERSION, f"#define {stage}_SHADER"]
    lines += [f"#define {k} {v}" for k, v in sorted((defines or {}).items())]
    return "\n".join(lines) + "\n#line 1\n" + _expand(_text(name))
