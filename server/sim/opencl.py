"""OpenCL runtime: the device chosen on purpose, one context and queue, and guarded program builds.

Which device (:func:`choose_device`)
-----------------------------------
``PYOPENCL_CTX`` (pyopencl's own convention, e.g. ``0:0``) names a device and
is obeyed.  Otherwise every device of every platform is ranked:

1. GPUs first (any driver);
2. then CPU drivers other than PoCL (Intel's, AMD's);
3. then PoCL builds, the newest LLVM first (a newer LLVM knows more CPUs: the
   PoCL that pip brings, 3.0-rc2 with LLVM 14, cannot compile at all for a CPU
   newer than LLVM 14 knows, such as AMD Zen 5, and aborts on some kernels on Zen 4);
4. ties in the ICD loader's order.

The first device in that order whose platform passes a smoke build (in a child
process, :mod:`flatcloud.server.sim.build_guard`) is used, and the choice is logged
with the devices skipped and why.  ``flatcloud doctor`` prints it all.

Programs (:meth:`Runtime.build`)
--------------------------------
Each program is first built and launched once in a child process; only a
program that survived is built here.  A caller may name fallback variants (the
automaton's scalar draws, the smoothing's per-cell kernels): the first whose
child survives is used, and a fallback is logged in one line naming the
program, the device, the driver and the CPU.  When none survives, the build
raises :class:`DeviceUnusable` (exit 1, one line), never an abort.  Programs
are cached per context, keyed on kernel file and build options.
"""

from __future__ import annotations

import functools
import logging
import os
import re
import warnings
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np
import pyopencl as cl

from flatcloud.core.errors import BadInput, Failure
from flatcloud.core import probes
from flatcloud.server.sim import build_guard

log = logging.getLogger("flatcloud.server")


class DeviceUnusable(Failure):
    """No OpenCL device, or none that can build the programs a scene needs (the message says which and why)."""


def kernel_dir() -> Path:
    return Path(str(resources.files("flatcloud.kernels").joinpath("cl", "flatcloud.h"))).parent


_INCLUDE = re.compile(r'^\s*#include\s+"([^"]+)"\s*$', re.MULTILINE)


@functools.cache
def kernel_source(name: str) -> str:
    """Program ``name`` of kernels/cl with its ``#include "..."`` headers written in (``#line`` keeps the compiler's
    file and line numbers right).  So a build is a function of its source and its options alone: no ``-I`` path in
    the options, no header read from disk at build time, and the build guard's verdicts and PoCL's kernel cache
    keyed on what is compiled, wherever the package is installed."""
    text = (kernel_dir() / name).read_text()

    def include(match: re.Match) -> str:
        header = match.group(1)
        if header == name or "/" in header:
            raise ValueError(f"kernels/cl/{name}: #include \"{header}\" (a header of kernels/cl, once)")
        line = text.count("\n", 0, match.start()) + 2
        return f'#line 1 "{header}"\n{kernel_source(header)}\n#line {line} "{name}"'
    return _INCLUDE.sub(include, text)


def _llvm_rank(version: str) -> tuple[int, ...]:
    return tuple(int(x) for x in version.split(".")) if version else ()


def device_rank(device: cl.Device) -> tuple:
    """The sort key of :func:`choose_device`'s rule: GPUs, other CPU drivers, PoCL by newest LLVM."""
    pocl = build_guard.is_pocl({"platform": device.platform.name, "platform_version": device.platform.version})
    llvm = _llvm_rank(build_guard.llvm_version(device.platform.version))
    return (0 if device.type & cl.device_type.GPU else 1, 1 if pocl else 0, tuple(-x for x in llvm))


def describe_device(device: cl.Device) -> str:
    """'PoCL 3.1+debian (LLVM 15.0.6) / pthread-skylake-avx512-AMD EPYC': platform, version, LLVM, device."""
    plat = device.platform
    version = plat.version.strip().removeprefix("OpenCL ").split("  ")[0]
    llvm = build_guard.llvm_version(plat.version)
    return f"{plat.name.strip()} {version}{f' (LLVM {llvm})' if llvm else ''} / {device.name.strip()}"


def smoke_test(device: cl.Device) -> build_guard.Verdict:
    """Whether ``device``'s compiler builds and runs a trivial kernel (in a child; the verdict is cached)."""
    if not build_guard.guard_enabled():
        return build_guard.Verdict(True, "not probed (FLATCLOUD_BUILD_GUARD=0)")
    return build_guard.probe(device, build_guard.SMOKE_NAME, build_guard.SMOKE_SOURCE, [], {"smoke": (64,)}, 256)


@dataclass
class DeviceChoice:
    """The device used, why, and every device passed over with its reason."""

    device: cl.Device
    reason: str
    skipped: list[tuple[str, str]] = field(default_factory=list)


def all_devices() -> list[cl.Device]:
    try:
        platforms = cl.get_platforms()
    except cl.Error as exc:   # the ICD loader finds no platform at all
        raise DeviceUnusable(f"no OpenCL platform found ({exc}); pip's pocl-binary-distribution or a system ICD "
                             "such as Debian's pocl-opencl-icd provides one") from None
    return [d for p in platforms for d in p.get_devices()]


def choose_device() -> DeviceChoice:
    """The device by the module's rule (``PYOPENCL_CTX`` obeyed), smoke-tested; DeviceUnusable when none works."""
    if os.environ.get("PYOPENCL_CTX"):
        try:
            device = cl.create_some_context(interactive=False).devices[0]
        except (RuntimeError, ValueError, cl.Error) as exc:
            here = "; ".join(f"{i}:{j} {describe_device(d)}" for i, p in enumerate(cl.get_platforms())
                             for j, d in enumerate(p.get_devices()))
            raise BadInput(f"PYOPENCL_CTX={os.environ['PYOPENCL_CTX']!r} names no OpenCL device here ({exc}); "
                           f"the devices are: {here or 'none'}") from None
        verdict = smoke_test(device)
        if not verdict.ok:
            raise DeviceUnusable(f"PYOPENCL_CTX={os.environ['PYOPENCL_CTX']} names {describe_device(device)}, "
                                 f"which cannot build a trivial kernel: {verdict.detail}")
        return DeviceChoice(device, f"PYOPENCL_CTX={os.environ['PYOPENCL_CTX']}")
    devices = all_devices()
    if not devices:
        raise DeviceUnusable("no OpenCL device found (is pocl-binary-distribution installed?)")
    ranked = sorted(devices, key=device_rank)      # stable: ties keep the loader's order
    skipped: list[tuple[str, str]] = []
    for device in ranked:
        verdict = smoke_test(device)
        if verdict.ok:
            kind = "GPU" if device.type & cl.device_type.GPU else "CPU device"
            why = f"the first {kind} by the rule (GPU, other CPU drivers, PoCL by newest LLVM) whose compiler works"
            return DeviceChoice(device, why, skipped)
        skipped.append((describe_device(device), verdict.detail))
    cpu = build_guard.host_cpu()
    raise DeviceUnusable("no OpenCL device can compile a kernel on this host (" + cpu["model"] + "): "
                         + "; ".join(f"{name}: {why}" for name, why in skipped)
                         + ". Install a newer OpenCL, e.g. Debian's pocl-opencl-icd (PoCL 3.1, LLVM 15); see flatcloud doctor")


class _Kernels(dict):
    """A program's kernels by name; a name it lacks is a driver's broken build (a kernel cache a crash left
    half-written, say), said in one line."""

    def __init__(self, filename: str, kernels: dict) -> None:
        super().__init__(kernels)
        self.filename = filename

    def __missing__(self, name: str):
        raise DeviceUnusable(f"the OpenCL driver built {self.filename} without its kernel {name!r} (a broken build in "
                             f"its kernel cache? PoCL keeps it in {build_guard.pocl_cache_dir()}); remove that cache and start again")


@dataclass
class Runtime:
    """A context, an in-order profiling queue and the programs built on them."""

    ctx: cl.Context
    queue: cl.CommandQueue
    _programs: dict = field(default_factory=dict, repr=False)
    _probed: dict = field(default_factory=dict, repr=False)       # program key: the kernels launched in a child
    #: one line per program variant chosen over another (a fallback), for the log and ``flatcloud doctor``
    fallbacks: list[str] = field(default_factory=list, repr=False)

    @classmethod
    def create(cls, device: cl.Device | None = None) -> "Runtime":
        if device is None:
            choice = choose_device()
            device = choice.device
            cpu = build_guard.host_cpu()
            log.info("OpenCL: %s, driver %s; CPU %s, %s; %s", describe_device(device), device.driver_version.strip(),
                     cpu["model"] or cpu["machine"], build_guard.vector_features(cpu["flags"]), choice.reason)
            for name, why in choice.skipped:
                log.info("OpenCL: skipped %s: %s", name, why)
        ctx = cl.Context([device])
        queue = cl.CommandQueue(ctx, properties=cl.command_queue_properties.PROFILING_ENABLE)
        return cls(ctx, queue)

    @property
    def device(self) -> cl.Device:
        return self.ctx.devices[0]

    @property
    def device_name(self) -> str:
        d = self.device
        return f"{d.platform.name.strip()} / {d.name.strip()}"

    def _options(self, defines: dict[str, object]) -> list[str]:
        return [f"-D{k}={v}" for k, v in sorted(defines.items())]

    def build(self, filename: str, variants: list[tuple[str, dict[str, object]]], launches: dict | None = None,
              probe_bytes: int = 1 << 16) -> tuple[str, dict[str, cl.Kernel]]:
        """The first of ``variants`` (name, defines) whose build survives, built here: (its name, its kernels).

        ``launches`` names the kernels the caller will launch and their global sizes.  A variant is
        first built, and those kernels launched once, in a child process
        (:func:`flatcloud.server.sim.build_guard.probe`) unless this process did so already; a variant
        passed over is logged once.
        """
        failures: list[str] = []
        launches = dict(launches or {})
        for variant, defines in variants:
            options = self._options(defines)
            key = (filename, tuple(options))
            probed = self._probed.setdefault(key, set())
            if build_guard.guard_enabled() and (key not in self._programs or not set(launches) <= probed):
                verdict = build_guard.probe(self.device, filename, kernel_source(filename), options, launches, probe_bytes)
                if not verdict.ok:
                    failures.append(f"{filename}{f' ({variant})' if variant else ''}: {verdict.detail}")
                    continue
                probed.update(launches)
            if key not in self._programs:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", cl.CompilerWarning)
                    try:
                        self._programs[key] = cl.Program(self.ctx, kernel_source(filename)).build(options=options)
                    except cl.Error as exc:     # a refusal, not a crash (with the guard off, the first time it shows)
                        failures.append(f"{filename}{f' ({variant})' if variant else ''}: "
                                        f"{probes.last_words(str(exc), None)}")
                        continue
            if failures:
                cpu = build_guard.host_cpu()
                note = (f"{filename}: using the {variant} variant on {describe_device(self.device)} "
                        f"(driver {self.device.driver_version.strip()}, CPU {cpu['model']}): " + "; ".join(failures))
                if note not in self.fallbacks:
                    self.fallbacks.append(note)
                    log.warning("OpenCL fallback: %s", note)
            return variant, _Kernels(filename, {k.function_name: k for k in self._programs[key].all_kernels()})
        cpu = build_guard.host_cpu()
        raise DeviceUnusable(f"OpenCL cannot build {filename} on {describe_device(self.device)} (driver "
                             f"{self.device.driver_version.strip()}, CPU {cpu['model']}, {build_guard.vector_features(cpu['flags'])}): "
                             + "; ".join(failures) + ". Try another device with PYOPENCL_CTX, or see flatcloud doctor")

    def kernels(self, filename: str, defines: dict[str, object], launches: dict, probe_bytes: int = 1 << 16) -> dict[str, cl.Kernel]:
        """Fresh kernel objects of a cached program, by name (kernels hold their arguments: one set per user):
        :meth:`build` with one variant; ``launches`` names the kernels the caller launches (kernel: global size)."""
        return self.build(filename, [("", defines)], launches, probe_bytes)[1]

    def buffer(self, nbytes: int) -> cl.Buffer:
        return cl.Buffer(self.ctx, cl.mem_flags.READ_WRITE, size=max(int(nbytes), 4))

    def upload(self, array: np.ndarray) -> cl.Buffer:
        return cl.Buffer(self.ctx, cl.mem_flags.READ_WRITE | cl.mem_flags.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(array))


@functools.cache
def default_runtime() -> Runtime:
    return Runtime.create()


def kernel_variant(env: str, variants: tuple[str, ...], what: str) -> str:
    """The kernel variant the environment variable ``env`` names (default: the first of ``variants``).

    Variants are kept to be measured against each other (``flatcloud bench sim``); an unknown name is refused.
    """
    from flatcloud.core.errors import BadInput

    name = os.environ.get(env, "").strip() or variants[0]
    if name not in variants:
        raise BadInput(f"{env}={name!r} is not {what} variant (known: {', '.join(variants)})")
    return name
