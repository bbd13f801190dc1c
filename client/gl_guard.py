"""The viewer's GL compute shaders compiled and dispatched once in a child process first.

Mesa's llvmpipe compiles a shader with LLVM when it is first dispatched, inside
the viewer's process; an LLVM abort there (``LLVM ERROR: Cannot emit physreg
copy instruction``, seen on AVX-512 hosts) would end the viewer.  So
:class:`~flatcloud.client.gl_smoothing.GLSmoothing` asks :func:`check` about
each program it builds: a worker process (``python -m flatcloud.client.gl_guard``,
:mod:`flatcloud.core.probes`) compiles it in a headless EGL context of its own,
binds zeroed buffers and images, dispatches one work group and waits; the
verdict is kept on disk, keyed by the GL renderer, version and vendor, the CPU
and the source.  A program that did not survive raises :class:`GLUnusable`,
and the cell viewer smooths in NumPy instead (client/gl_cell_replica.py).
"""

from __future__ import annotations

from flatcloud.core import probes
from flatcloud.core.errors import Failure

MODULE = "flatcloud.client.gl_guard"


class GLUnusable(Failure):
    """The GL driver cannot compile or run one of the viewer's programs (the message names it and why)."""


def identity(ctx) -> dict[str, str]:
    info = ctx.info
    return {k: str(info.get(k, "")) for k in ("GL_RENDERER", "GL_VERSION", "GL_VENDOR")}


def check(ctx, filename: str, source: str, defines: dict[str, object], probe_bytes: int = 1 << 16) -> None:
    """Raise GLUnusable unless ``source`` (a compute shader of ``filename`` built with ``defines``) compiles and
    dispatches in a child; nothing is probed with ``FLATCLOUD_BUILD_GUARD=0``."""
    if not probes.guard_enabled():
        return
    ident = identity(ctx)
    key = probes.verdict_key("gl", ident, filename, source, {"probe_bytes": int(probe_bytes)})
    request = {"file": filename, "source": source, "defines": sorted(defines), "probe_bytes": int(probe_bytes)}
    verdict = probes.probe(MODULE, key, request)
    if not verdict.ok:
        passes = " ".join(k for k in sorted(defines) if k.startswith("PASS_")) or "program"
        raise GLUnusable(f"the GL driver ({ident['GL_RENDERER']}, {ident['GL_VERSION']}) cannot run {filename} "
                         f"{passes}: {verdict.detail}")


# -- the child's side --------------------------------------------------------------------------------------------

_context: list = []


def _probe_one(request: dict) -> dict:
    import moderngl

    from flatcloud.client.gl_support import create_headless_context

    if not _context:
        _context.append(create_headless_context())
    ctx = _context[0]
    try:
        prog = ctx.compute_shader(request["source"])
    except moderngl.Error as exc:
        return {"ok": False, "detail": probes.last_words(str(exc), None)}
    probes.crash_if_injected(request, set(request["defines"]))
    size = max(int(request["probe_bytes"]), 64)
    buffers = [ctx.buffer(reserve=size) for _ in range(6)]
    fmt = "u2" if "r16ui" in request["source"] else "u1"
    textures = [ctx.texture((8, 8), 1, dtype=fmt), ctx.texture((8, 8), 1, dtype="f4")]
    try:
        for binding, buf in enumerate(buffers):
            buf.clear()
            buf.bind_to_storage_buffer(binding)
        textures[0].bind_to_image(0, read=True, write=True)
        textures[1].bind_to_image(1, read=False, write=True)
        prog.run(1, 1, 1)              # llvmpipe compiles here
        ctx.finish()
    finally:
        for obj in (prog, *buffers, *textures):
            obj.release()
    return {"ok": True}


if __name__ == "__main__":
    probes.serve(_probe_one)
