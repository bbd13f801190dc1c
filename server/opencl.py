"""OpenCL runtime: one context and queue, and one program cache.

PoCL on the CPU is the default; a GPU is used when one is present.  Set
``PYOPENCL_CTX`` (pyopencl's own convention, e.g. ``0:0``) to pick a device
explicitly.  Programs are cached per context, keyed on kernel file and
build options (pyopencl also caches the binaries on disk).
"""

from __future__ import annotations

import functools
import os
import warnings
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np
import pyopencl as cl


def kernel_dir() -> Path:
    return Path(str(resources.files("flatcloud.kernels").joinpath("flatcloud.h"))).parent


@functools.cache
def kernel_source(name: str) -> str:
    return (kernel_dir() / name).read_text()


def _pick_device() -> cl.Device:
    devices = [d for p in cl.get_platforms() for d in p.get_devices()]
    if not devices:
        raise RuntimeError("no OpenCL device found (is pocl-binary-distribution installed?)")
    gpus = [d for d in devices if d.type & cl.device_type.GPU]
    return (gpus or devices)[0]


@dataclass
class Runtime:
    """A context, an in-order profiling queue and the programs built on them."""

    ctx: cl.Context
    queue: cl.CommandQueue
    _programs: dict = field(default_factory=dict, repr=False)

    @classmethod
    def create(cls) -> "Runtime":
        if os.environ.get("PYOPENCL_CTX"):
            ctx = cl.create_some_context(interactive=False)
        else:
            ctx = cl.Context([_pick_device()])
        queue = cl.CommandQueue(ctx, properties=cl.command_queue_properties.PROFILING_ENABLE)
        return cls(ctx, queue)

    @property
    def device(self) -> cl.Device:
        return self.ctx.devices[0]

    @property
    def device_name(self) -> str:
        d = self.device
        return f"{d.platform.name.strip()} / {d.name.strip()}"

    def program(self, filename: str, defines: dict[str, object]) -> cl.Program:
        """Build (once) ``kernels/filename`` with ``-D`` defines."""
        options = tuple(f"-D{k}={v}" for k, v in sorted(defines.items()))
        key = (filename, options)
        if key not in self._programs:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", cl.CompilerWarning)
                self._programs[key] = cl.Program(self.ctx, kernel_source(filename)).build(
                    options=[*options, "-I", str(kernel_dir())]
                )
        return self._programs[key]

    def kernels(self, filename: str, defines: dict[str, object]) -> dict[str, cl.Kernel]:
        """Fresh kernel objects of a cached program, by name (kernels hold their arguments: one set per user)."""
        return {k.function_name: k for k in self.program(filename, defines).all_kernels()}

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
    from flatcloud.errors import BadInput

    name = os.environ.get(env, "").strip() or variants[0]
    if name not in variants:
        raise BadInput(f"{env}={name!r} is not {what} variant (known: {', '.join(variants)})")
    return name
