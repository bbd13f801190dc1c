"""OpenCL programs built and first launched in a child process, so that no compiler crash ends the weather.

Theory of operation
-------------------
An OpenCL compiler runs inside the process that calls it.  When it aborts
(LLVM's ``LLVM ERROR: ...``) or segfaults, in ``clBuildProgram`` or in the
work-group compile of a first launch, it takes the daemon or the viewer with
it, and PoCL's on-disk kernel cache keeps the half-built program for the next
start.  So before the process builds a program it has not built before, a
child (``python -m flatcloud.server.sim.build_guard``) does it first:

* the child (one worker process, kept for the next probe until a crash ends
  it) opens the same platform and device, builds the program's real
  source with its real options (the grid sizes are defines) and launches
  once each kernel the host will launch, with the real global sizes the host
  names and the local size left to the driver as the host leaves it, on one
  zeroed buffer for every pointer and 0 for every scalar;
* the child compiles into a PoCL cache directory of its own; only once it
  exited cleanly are its binaries adopted into the parent's cache (so the
  parent's build is a cache hit), and a crash never touches that cache;
* the verdict (ok, or the crash and the compiler's last words) is kept on disk
  (:mod:`flatcloud.core.probes`), keyed by the platform, device and driver
  versions, the CPU's model and flags, the source's hash, the options and the
  launch sizes: a known program costs one file read at the next start.

The caller (:meth:`flatcloud.server.sim.opencl.Runtime.build`) then builds in
its own process, or tries the next variant when the verdict is a crash.
``FLATCLOUD_FAULT_BUILD`` and ``FLATCLOUD_BUILD_GUARD`` (:mod:`flatcloud.core.probes`)
inject crashes and turn the guard off.
"""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

from flatcloud.core import probes
from flatcloud.core.probes import Verdict, guard_enabled, host_cpu, vector_features

__all__ = ["SMOKE_NAME", "SMOKE_SOURCE", "Verdict", "device_identity", "guard_enabled", "host_cpu", "is_pocl",
           "llvm_version", "pocl_cache_dir", "probe", "vector_features"]

MODULE = "flatcloud.server.sim.build_guard"

#: The platform smoke test: a kernel every OpenCL C compiler must build.
SMOKE_NAME = "smoke"
SMOKE_SOURCE = "__kernel void smoke(__global uint *a, uint k) { const size_t i = get_global_id(0); a[i] = a[i] * 3u + k; }\n"


def llvm_version(platform_version: str) -> str:
    """The LLVM version a PoCL platform names in its version string ('14.0.6'), or ''."""
    m = re.search(r"LLVM\s+(\d+(?:\.\d+)*)", platform_version)
    return m.group(1) if m else ""


def device_identity(device) -> dict[str, object]:
    """What picks the same device in a child process, and what a verdict depends on."""
    import pyopencl as cl

    platforms = cl.get_platforms()
    pidx = next(i for i, p in enumerate(platforms) if p.int_ptr == device.platform.int_ptr)
    didx = next(i for i, d in enumerate(platforms[pidx].get_devices()) if d.int_ptr == device.int_ptr)
    return {"platform_index": pidx, "device_index": didx, "platform": device.platform.name.strip(),
            "platform_version": device.platform.version.strip(), "device": device.name.strip(),
            "driver": device.driver_version.strip(), "device_version": device.version.strip()}


def is_pocl(identity: dict) -> bool:
    return "Portable Computing Language" in str(identity["platform"]) or "PoCL" in str(identity["platform_version"])


def pocl_cache_dir() -> Path | None:
    """The PoCL kernel cache of this process (None when PoCL's cache is off)."""
    if os.environ.get("POCL_KERNEL_CACHE", "1").strip() == "0":
        return None
    if os.environ.get("POCL_CACHE_DIR"):
        return Path(os.environ["POCL_CACHE_DIR"])
    return Path(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache")) / "pocl" / "kcache"


def _adopt(child_cache: Path, parent_cache: Path) -> None:
    """Copy the child's PoCL cache files the parent lacks, or holds otherwise, into the parent's cache (PoCL's
    temp files stay behind; a worker's cache grows with every build it survives, and only what is new is copied).

    Files are replaced, not only added: the child's build survived, so its files are good, and an entry a
    crash left behind in the parent's cache (a program without its kernels) is mended by them."""
    for folder, dirs, files in os.walk(child_cache):
        dirs[:] = [d for d in dirs if not d.startswith("tempfile")]
        rel = Path(folder).relative_to(child_cache)
        for name in files:
            if name.startswith("tempfile") or name == "last_accessed" or rel == Path("."):
                continue
            source, target = Path(folder) / name, parent_cache / rel / name
            st = source.stat()
            try:
                tt = target.stat()
                if (tt.st_mtime_ns, tt.st_size) == (st.st_mtime_ns, st.st_size):
                    continue                 # copied before (copy2 keeps the time), and untouched since
            except FileNotFoundError:
                pass
            target.parent.mkdir(parents=True, exist_ok=True)
            tmp = target.with_name(f".{name}.flatcloud-{os.getpid()}")
            shutil.copy2(source, tmp)
            os.replace(tmp, target)          # whole files only: PoCL never reads a half-copied binary


def probe(device, filename: str, source: str, options: list[str], launches: dict | None = None,
          probe_bytes: int = 1 << 16, includes: str = "") -> Verdict:
    """Build ``source`` (``filename`` names it) with ``options`` for ``device`` and launch the kernels
    ``launches`` names (kernel: global size) once, in a child process; the verdict, from the cache
    when this exact build was probed before.  ``probe_bytes``: the largest buffer those sizes index;
    ``includes``: the text of the headers the source includes (part of the verdict's key, not of the build,
    so the child's binary is the very one this process would build)."""
    launches = {k: list(v) for k, v in (launches or {}).items()}
    identity = device_identity(device)
    driver = {k: v for k, v in identity.items() if not k.endswith("_index")}
    key = probes.verdict_key("opencl", driver, filename, source + includes, {"options": options, "launches": launches})
    request = {"identity": identity, "file": filename, "source": source, "options": options,
               "launches": launches, "probe_bytes": int(probe_bytes)}
    parent_cache = pocl_cache_dir()

    def env(folder: Path) -> dict[str, str]:       # the worker's own PoCL cache: a crash never touches ours
        (folder / "pocl").mkdir(exist_ok=True)
        return {"POCL_CACHE_DIR": str(folder / "pocl"), "PYOPENCL_NO_CACHE": "1"}

    def adopt(folder: Path) -> None:
        if is_pocl(identity) and parent_cache is not None:
            _adopt(folder / "pocl", parent_cache)
    return probes.probe(MODULE, key, request, env, adopt)


# -- the child's side -------------------------------------------------------------------------------------------

_contexts: dict = {}     # the worker's contexts, by (platform, device) index


def _probe_one(request: dict) -> dict:
    import warnings

    import numpy as np
    import pyopencl as cl

    ident = request["identity"]
    where = (ident["platform_index"], ident["device_index"])
    if where not in _contexts:
        device = cl.get_platforms()[where[0]].get_devices()[where[1]]
        if device.name.strip() != ident["device"]:
            return {"ok": False, "detail": f"device {where[1]} of platform {where[0]} is {device.name.strip()!r}, "
                                           f"not {ident['device']!r}"}
        ctx = cl.Context([device])
        _contexts[where] = (ctx, cl.CommandQueue(ctx))
    ctx, queue = _contexts[where]
    options, source = list(request["options"]), request["source"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", cl.CompilerWarning)
        try:
            program = cl.Program(ctx, source).build(options=options)
        except cl.Error as exc:
            return {"ok": False, "detail": probes.last_words(str(exc), None)}    # pyopencl's message holds the build log
    probes.crash_if_injected(request, {o[2:].split("=", 1)[0] for o in options if o.startswith("-D")})
    buf = cl.Buffer(ctx, cl.mem_flags.READ_WRITE | cl.mem_flags.COPY_HOST_PTR,
                    hostbuf=np.zeros(max(int(request["probe_bytes"]), 64) // 4, np.uint32))
    # Each argument takes the first of these its kernel accepts: the zeroed buffer for a pointer,
    # else a zero of the scalar's size (clSetKernelArg refuses a size that is not the argument's).
    candidates = (buf, np.uint32(0), np.uint64(0), np.uint16(0), np.uint8(0), cl.LocalMemory(16))
    launches = request["launches"]
    try:
        for kernel in program.all_kernels():
            if kernel.function_name not in launches:
                continue                 # a kernel this host does not launch is never compiled for a work-group
            for i in range(kernel.num_args):
                for value in candidates:
                    try:
                        kernel.set_arg(i, value)
                        break
                    except cl.Error:
                        continue
                else:
                    return {"ok": False, "detail": f"no zero value fits argument {i} of kernel {kernel.function_name}"}
            cl.enqueue_nd_range_kernel(queue, kernel, tuple(launches[kernel.function_name]), None)
            queue.finish()
    except cl.Error as exc:
        return {"ok": False, "detail": f"launching a kernel of {request['file']} failed: {exc}"}
    finally:
        buf.release()
    return {"ok": True}


if __name__ == "__main__":
    probes.serve(_probe_one)
