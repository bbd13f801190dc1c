"""No compiler crash ends the process: builds probed in a child, fallbacks chosen, verdicts cached.

Crashes are injected with FLATCLOUD_FAULT_BUILD (the child aborts or segfaults as LLVM does), so every
fallback runs on every host, whether or not its own compiler would crash.
"""

from __future__ import annotations

import os
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest

from helpers import make_scene, random_state
from flatcloud.core import probes
from flatcloud.server.sim import build_guard
from flatcloud.server.sim.opencl import DeviceUnusable, Runtime, choose_device, device_rank
from flatcloud.server.sim.pipeline import Pipeline
from flatcloud.server.sim.twin import ReferenceSimulation


@pytest.fixture
def fresh(monkeypatch, tmp_path, runtime):
    """A runtime of its own (no programs built yet) on the session's device, verdicts in a fresh folder."""
    monkeypatch.setenv(probes.CACHE_ENV, str(tmp_path / "verdicts"))
    monkeypatch.delenv(probes.FAULT_ENV, raising=False)
    monkeypatch.delenv(probes.GUARD_ENV, raising=False)
    yield lambda: Runtime.create(runtime.device)
    probes.close_workers()


def unique_kernel() -> str:
    """A kernel no cache has seen (PoCL hashes the preprocessed source: a comment would not make it new)."""
    return build_guard.SMOKE_SOURCE.replace("3u", f"{uuid.uuid4().int % (1 << 31)}u")


def run_against_twin(rt, scene, ticks=4):
    dev = Pipeline(scene, random_state(scene.shape, seed=5), runtime=rt)
    ref = ReferenceSimulation(scene, random_state(scene.shape, seed=5))
    for _ in range(ticks):
        dev.step()
        ref.step()
        got, want = dev.state(), ref.state()
        for name in ("hum", "act", "cld"):
            assert np.array_equal(getattr(got, name), getattr(want, name)), f"{name} at tick {want.tick}"
        assert np.array_equal(dev.atlas(), ref.atlas()), f"atlas at tick {want.tick}"
    return dev


SCENE = dict(size=(70, 9, 6), wind=(0.5, -33, 1 / 3, 2.5, 0, 40), p_ext=0.2, p_hum=0.05, p_act=0.01)


@pytest.mark.parametrize("kind, signal_name", [("", "SIGABRT"), ("@segv", "SIGSEGV")])
def test_a_crashing_vector_build_falls_back_to_the_scalar_draws_bit_exact(fresh, monkeypatch, kind, signal_name):
    monkeypatch.setenv(probes.FAULT_ENV, f"automaton.cl-SCALAR_DRAWS{kind}")
    rt = fresh()
    dev = run_against_twin(rt, make_scene(**SCENE))
    assert set(dev.automaton.draws.values()) == {"scalar"}
    assert len(rt.fallbacks) == 1
    note = rt.fallbacks[0]
    assert "automaton.cl: using the scalar variant" in note and signal_name in note and "LLVM ERROR" in note
    assert "\n" not in note


def test_without_a_crash_the_vector_draws_are_kept(fresh):
    rt = fresh()
    dev = run_against_twin(rt, make_scene(**SCENE), ticks=2)
    assert set(dev.automaton.draws.values()) == {"vector"} and rt.fallbacks == []


def test_a_crashing_swar_smoothing_falls_back_to_the_per_cell_kernels(fresh, monkeypatch):
    monkeypatch.setenv(probes.FAULT_ENV, "smoothing.cl+LANES")
    rt = fresh()
    dev = run_against_twin(rt, make_scene((64, 8, 5), radius=1, frames=2, kernel="box"))
    assert dev.smoothing.lanes == 1
    assert any(n.startswith("smoothing.cl: using the cell variant") for n in rt.fallbacks)


def test_when_every_variant_crashes_the_error_is_one_line_naming_program_device_and_cpu(fresh, monkeypatch):
    monkeypatch.setenv(probes.FAULT_ENV, "automaton.cl")
    rt = fresh()
    with pytest.raises(DeviceUnusable) as err:
        Pipeline(make_scene(**SCENE), runtime=rt)
    text = str(err.value)
    assert "\n" not in text and err.value.exit_code == 1
    assert "cannot build automaton.cl" in text and rt.device.name.strip() in text
    assert build_guard.host_cpu()["model"] in text and "(vector)" in text and "(scalar)" in text


def test_verdicts_are_cached_and_a_known_build_starts_no_child(fresh, runtime):
    fresh()
    source = unique_kernel()
    first = build_guard.probe(runtime.device, "cached.cl", source, [], {"smoke": (8,)})
    assert first.ok and not first.cached
    probes.close_workers()
    again = build_guard.probe(runtime.device, "cached.cl", source, [], {"smoke": (8,)})
    assert again.ok and again.cached
    assert probes._workers == {}, "a cached verdict must not start a worker"
    # another launch size is another build to probe
    assert not build_guard.probe(runtime.device, "cached.cl", source, [], {"smoke": (16,)}).cached


def test_a_crash_never_reaches_the_parents_kernel_cache_and_a_survivor_is_adopted(fresh, monkeypatch, runtime):
    fresh()
    parent = build_guard.pocl_cache_dir()
    if parent is None or not build_guard.is_pocl(build_guard.device_identity(runtime.device)):
        pytest.skip("the device is not PoCL with its kernel cache on")

    def files():
        return {p for p in parent.rglob("*") if p.is_file()} if parent.exists() else set()
    before = files()
    monkeypatch.setenv(probes.FAULT_ENV, "poisoned.cl")
    crashed = build_guard.probe(runtime.device, "poisoned.cl", unique_kernel(),
                                [], {"smoke": (8,)})
    assert not crashed.ok and "SIGABRT" in crashed.detail
    assert files() == before, "a crashed build left files in the parent's PoCL cache"
    monkeypatch.delenv(probes.FAULT_ENV)
    source = unique_kernel()
    survived = build_guard.probe(runtime.device, "adopted.cl", source, [], {"smoke": (8,)})
    assert survived.ok
    added = files() - before
    programs = [p for p in added if p.name == "program.bc"]
    assert programs, "the surviving build's binary was not adopted"
    # an entry a crash left broken is mended by the next survivor of the same build
    good = programs[0].read_bytes()
    programs[0].write_bytes(good[:16])
    assert build_guard.probe(runtime.device, "adopted.cl", source, [], {"smoke": (16,)}).ok
    assert programs[0].read_bytes() == good


def test_a_build_error_is_a_verdict_with_the_compilers_line_not_a_crash(fresh, runtime):
    fresh()
    verdict = build_guard.probe(runtime.device, "broken.cl", "__kernel void k(__global uint *a) { a[0] = undefined_name; }\n",
                                [], {"k": (1,)})
    assert not verdict.ok and "undefined_name" in verdict.detail and "the build failed" in verdict.detail


def test_a_platform_whose_smoke_build_crashes_is_skipped_and_none_left_is_one_clear_error(fresh, monkeypatch):
    monkeypatch.setenv(probes.FAULT_ENV, "smoke")
    monkeypatch.delenv("PYOPENCL_CTX", raising=False)
    with pytest.raises(DeviceUnusable) as err:
        choose_device()
    text = str(err.value)
    assert "no OpenCL device can compile a kernel" in text and "SIGABRT" in text and "\n" not in text


def test_the_cli_reports_an_unbuildable_device_in_one_line_and_exit_1(tmp_path):
    env = dict(os.environ, **{probes.FAULT_ENV: "automaton.cl", probes.CACHE_ENV: str(tmp_path / "verdicts")})
    out = tmp_path / "state.npz"
    done = subprocess.run([sys.executable, "-m", "flatcloud", "sim", "--ticks", "3", "--out", str(out)],
                          capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 1, done.stderr
    errors = [ln for ln in done.stderr.splitlines() if ln.startswith("flatcloud: error:")]
    assert len(errors) == 1 and "cannot build automaton.cl" in errors[0]
    assert "Traceback" not in done.stderr and not out.exists()


@pytest.mark.parametrize("spec, filename, defined, want", [
    ("automaton.cl", "automaton.cl", {"FUSED"}, "abort"),
    ("automaton.cl-SCALAR_DRAWS", "automaton.cl", {"SCALAR_DRAWS"}, None),
    ("automaton.cl-SCALAR_DRAWS", "automaton.cl", {"FUSED"}, "abort"),
    ("smoothing.cl+LANES@segv", "smoothing.cl", {"LANES", "RADIUS"}, "segv"),
    ("smoothing.cl+LANES", "smoothing.cl", {"RADIUS"}, None),
    ("smoke, smoothing.glsl+PASS_Z_ATLAS", "smoothing.glsl", {"PASS_Z_ATLAS"}, "abort"),
    ("*", "anything.cl", set(), "abort"),
    ("", "automaton.cl", set(), None),
])
def test_fault_specs_name_builds_by_file_and_defines(monkeypatch, spec, filename, defined, want):
    monkeypatch.setenv(probes.FAULT_ENV, spec)
    assert probes.injected_fault(filename, defined) == want


class _Platform:
    def __init__(self, name, version):
        self.name, self.version = name, version


class _Device:
    def __init__(self, kind, platform, version):
        import pyopencl as cl

        self.type = cl.device_type.GPU if kind == "gpu" else cl.device_type.CPU
        self.platform = _Platform(platform, version)


def test_devices_rank_gpus_then_other_cpu_drivers_then_pocl_by_newest_llvm():
    pocl = "Portable Computing Language"
    devices = [
        _Device("cpu", pocl, "OpenCL 3.0 PoCL 3.0-rc2  Linux, Release, RELOC, LLVM 14.0.6, SLEEF"),
        _Device("cpu", "Intel(R) OpenCL", "OpenCL 3.0 LINUX"),
        _Device("cpu", pocl, "OpenCL 3.0 PoCL 3.1+debian  Linux, None+Asserts, RELOC, SPIR, LLVM 15.0.6, SLEEF"),
        _Device("gpu", "NVIDIA CUDA", "OpenCL 3.0 CUDA 12.4.131"),
    ]
    ranked = sorted(devices, key=device_rank)
    assert [d.platform.name for d in ranked] == ["NVIDIA CUDA", "Intel(R) OpenCL", pocl, pocl]
    assert "LLVM 15" in ranked[2].platform.version and "LLVM 14" in ranked[3].platform.version


@pytest.mark.pip_alone
def test_the_pocl_that_pip_brings_alone_runs_or_fails_in_one_line_never_aborts(tmp_path):
    """What a user gets from pip alone (system ICDs hidden): flatcloud either runs or says why in one line."""
    vendors = tmp_path / "no-vendors"
    vendors.mkdir()
    env = dict(os.environ, OCL_ICD_VENDORS=str(vendors), **{probes.CACHE_ENV: str(tmp_path / "verdicts")})
    env.pop("PYOPENCL_CTX", None)
    done = subprocess.run([sys.executable, "-m", "flatcloud", "sim", "--ticks", "3", "--out", str(tmp_path / "s.npz")],
                          capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode in (0, 1), f"exit {done.returncode}: {done.stderr[-2000:]}"
    assert "Traceback" not in done.stderr
    if done.returncode == 1:
        errors = [ln for ln in done.stderr.splitlines() if ln.startswith("flatcloud: error:")]
        assert len(errors) == 1 and "pocl-opencl-icd" in errors[0], done.stderr[-2000:]
        assert not Path(tmp_path / "s.npz").exists()


@pytest.mark.parametrize("fault, code, want", [
    ("", 0, ["fallbacks      none", "vector draws"]),
    ("automaton.cl-SCALAR_DRAWS", 0, ["fallback       automaton.cl: using the scalar variant", "scalar draws"]),
    ("automaton.cl", 1, ["failed         OpenCL cannot build automaton.cl"]),
])
def test_doctor_shows_the_device_chosen_and_the_variant_each_program_got(tmp_path, fault, code, want):
    env = dict(os.environ, **{probes.FAULT_ENV: fault, probes.CACHE_ENV: str(tmp_path / "verdicts")})
    done = subprocess.run([sys.executable, "-m", "flatcloud", "doctor", "--no-gl"], capture_output=True, text=True,
                          env=env, timeout=600)
    assert done.returncode == code, done.stdout + done.stderr
    assert "\n  chosen " in done.stdout and "smoke test builds" in done.stdout
    for text in want:
        assert text in done.stdout, done.stdout
    assert "Traceback" not in done.stderr


def test_a_kernel_a_program_lacks_is_a_one_line_error_not_a_key_error(fresh):
    rt = fresh()
    _, kernels = rt.build("automaton.cl", [("", {"NX": 32, "NY": 2, "NZ": 2, "NXW": 1, "LAST_MASK": "0xffffffffu"})],
                          {"wind": (1, 2, 2)}, 4096)
    with pytest.raises(DeviceUnusable, match="without its kernel 'growth_of_nothing'"):
        kernels["growth_of_nothing"]
    assert kernels["wind"].function_name == "wind"


def test_a_child_killed_from_outside_is_not_a_lasting_verdict_but_a_crash_is(fresh, monkeypatch, runtime):
    """Only the build's own outcome is kept: a worker killed by SIGKILL (the OOM killer, an operator) is tried again."""
    fresh()
    worker = probes.Worker(build_guard.MODULE, lambda folder: {})
    try:
        worker.proc.kill()
        worker.proc.wait()
        ok, detail, lasting = worker.ask({"file": "killed.cl"}, 10)
    finally:
        worker.close()
    assert not ok and "SIGKILL" in detail and not lasting
    monkeypatch.setenv(probes.FAULT_ENV, "crashed.cl")
    source = unique_kernel()
    assert not build_guard.probe(runtime.device, "crashed.cl", source, [], {"smoke": (8,)}).ok
    again = build_guard.probe(runtime.device, "crashed.cl", source, [], {"smoke": (8,)})
    assert not again.ok and again.cached and "SIGABRT" in again.detail


def test_a_pyopencl_ctx_that_names_no_device_is_bad_input_in_one_line(tmp_path):
    env = dict(os.environ, PYOPENCL_CTX="9:9", **{probes.CACHE_ENV: str(tmp_path / "verdicts")})
    done = subprocess.run([sys.executable, "-m", "flatcloud", "sim", "--ticks", "1"], capture_output=True, text=True,
                          env=env, timeout=300)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    (line,) = [ln for ln in done.stderr.splitlines() if ln.startswith("flatcloud: error:")]
    assert "PYOPENCL_CTX='9:9' names no OpenCL device" in line and "0:0 " in line


def test_with_the_guard_off_a_refused_build_is_still_one_line(fresh, monkeypatch):
    """FLATCLOUD_BUILD_GUARD=0 builds in this process: a compiler's refusal (not a crash) fails that variant too,
    and the last one refused is DeviceUnusable in one line, not pyopencl's traceback."""
    monkeypatch.setenv(probes.GUARD_ENV, "0")
    rt = fresh()
    broken = {"NX": "(", "NY": 2, "NZ": 2, "NXW": 1, "LAST_MASK": "0xffffffffu"}      # NX is not an expression
    with pytest.raises(DeviceUnusable) as err:
        rt.kernels("automaton.cl", broken, {"wind": (1, 2, 2)})
    assert "\n" not in str(err.value) and "cannot build automaton.cl" in str(err.value) and "the build failed" in str(err.value)


def test_a_program_is_built_from_its_own_text_so_no_header_path_can_go_missing(tmp_path, monkeypatch):
    """The header is written into each program (``#line`` keeps file and line numbers): the options carry no ``-I``
    path, so a verdict or a PoCL cache entry depends on what is compiled, not on where the package lies, and a
    header deleted or moved after start cannot turn a good build into a cached "file not found"."""
    from flatcloud.server.sim import opencl

    for name in ("automaton.cl", "smoothing.cl"):
        text = opencl.kernel_source(name)
        assert "#include" not in text and '#line 1 "flatcloud.h"' in text
        after = text.split('#line 1 "flatcloud.h"', 1)[1]
        assert f'"{name}"' in after.split("\n#line ", 1)[1].split("\n", 1)[0]       # back to the program's own lines
    rt = Runtime.__new__(Runtime)
    assert rt._options({"NX": 5, "FUSED": 1}) == ["-DFUSED=1", "-DNX=5"]
    bad = tmp_path / "cl"
    bad.mkdir()
    (bad / "loop.cl").write_text('#include "loop.cl"\n')
    monkeypatch.setattr(opencl, "kernel_dir", lambda: bad)
    opencl.kernel_source.cache_clear()
    try:
        with pytest.raises(ValueError, match='#include "loop.cl"'):
            opencl.kernel_source("loop.cl")
    finally:
        opencl.kernel_source.cache_clear()
