"""``flatcloud doctor``: what this host offers flatcloud, and what flatcloud would pick on it.

A user's first stop when something is off: the CPU and its vector features,
every OpenCL platform and device with its smoke build (in a child process),
the device chosen and why, the kernel variants a scene's programs get on it
(each built and launched once in a child first, so a crashing compiler is
reported, not suffered), and the OpenGL a viewer would draw with.
"""

from __future__ import annotations

import os

from flatcloud.core.errors import EXIT_FAILURE, EXIT_OK, FlatcloudError


def add_arguments(p) -> None:
    p.add_argument("scene", nargs="?", help="scene TOML file whose programs to probe (default: the built-in scene)")
    p.add_argument("--no-gl", action="store_true", help="skip the OpenGL check")


def _line(label: str, text: str) -> None:
    print(f"  {label:<14} {text}")


def run(args) -> int:
    from flatcloud.core import probes
    from flatcloud.server.sim.scene import load_scene

    scene = load_scene(args.scene)          # a bad scene is bad input before anything is probed
    cpu = probes.host_cpu()
    print("host")
    _line("cpu", f"{cpu['model'] or cpu['machine']} (vendor {cpu['vendor'] or '?'}, family/model {cpu['family'] or '?'})")
    _line("vector", probes.vector_features(cpu["flags"]))
    _line("guard", "on: programs are built and launched once in a child process first" if probes.guard_enabled()
          else f"off ({probes.GUARD_ENV}=0): programs are built in this process")
    _line("verdicts", str(probes.cache_dir()))
    if os.environ.get(probes.FAULT_ENV):
        _line("faults", f"{probes.FAULT_ENV}={os.environ[probes.FAULT_ENV]} (injected crashes)")
    ok = _opencl(scene)
    if not args.no_gl:
        ok = _opengl() and ok
    return EXIT_OK if ok else EXIT_FAILURE


def _opencl(scene) -> bool:
    import pyopencl as cl

    from flatcloud.server.sim import opencl

    print("opencl")
    try:
        devices = opencl.all_devices()
    except FlatcloudError as exc:
        _line("platforms", str(exc))
        return False
    for rank, device in enumerate(sorted(devices, key=opencl.device_rank), 1):
        verdict = opencl.smoke_test(device)
        kind = "GPU" if device.type & cl.device_type.GPU else "CPU"
        state = "builds" if verdict.ok else f"cannot build: {verdict.detail}"
        _line(f"#{rank} {kind}", f"{opencl.describe_device(device)}; smoke test {state}"
              f"{' (verdict cached)' if verdict.cached else ''}")
    if os.environ.get("PYOPENCL_CTX"):
        _line("override", f"PYOPENCL_CTX={os.environ['PYOPENCL_CTX']}")
    try:
        choice = opencl.choose_device()
    except FlatcloudError as exc:
        _line("chosen", f"none: {exc}")
        return False
    _line("chosen", f"{opencl.describe_device(choice.device)}, driver {choice.device.driver_version.strip()}: {choice.reason}")
    return _programs(scene, opencl.Runtime.create(choice.device))


def _programs(scene, rt) -> bool:
    from flatcloud.server.sim.automaton import draws_variants
    from flatcloud.server.sim.pipeline import Pipeline

    print(f"programs of {scene.source} ({scene.nx}x{scene.ny}x{scene.nz}, effects {', '.join(e.value for e in scene.effects)})")
    try:
        pipe = Pipeline(scene, runtime=rt)
        pipe.step()
        pipe.atlas()
    except FlatcloudError as exc:
        _line("failed", str(exc))
        return False
    a, sm = pipe.automaton, pipe.smoothing
    _line("automaton", f"{a.variant} kernels, {a.supply_variant} supply tables; draws tried in order: {', '.join(draws_variants())}")
    for program, draws in sorted(a.draws.items()):
        _line("", f"{program}: {draws} draws")
    _line("smoothing", "off (atlas = cld bits)" if not sm.enabled else
          (f"swar temporal pass ({sm.lanes} sums a word)" if sm.lanes > 1 else "per-cell temporal pass"))
    for note in rt.fallbacks:
        _line("fallback", note)
    if not rt.fallbacks:
        _line("fallbacks", "none: every first-choice variant built and launched")
    return True


def _opengl() -> bool:
    print("opengl")
    try:
        from flatcloud.client.gl_support import create_headless_context
    except ImportError as exc:
        _line("moderngl", f"not installed ({exc})")
        return False
    try:
        ctx = create_headless_context()
    except Exception as exc:              # noqa: BLE001 - any driver failure is the finding
        _line("context", f"no headless OpenGL 4.3 context through EGL: {exc}")
        return False
    info = ctx.info
    _line("renderer", f"{info.get('GL_RENDERER', '?')}, {info.get('GL_VERSION', '?')}")
    ctx.release()
    return True
