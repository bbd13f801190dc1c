"""Risky native work (a driver's compiler) run in a child process first, and the verdict kept on disk.

Theory of operation
-------------------
A GPU or CPU driver compiles kernels and shaders inside the process that
calls it; when its compiler aborts (``LLVM ERROR: ...``) or segfaults it takes
that process with it.  So flatcloud lets a child try first: a worker process
(``python -m MODULE``, one JSON request a line on stdin, one JSON answer a line
on stdout) is kept for the next probe until a crash ends it, and the next
probe starts a new one (a driver's start-up, about a second for PoCL, is paid
once per worker, not per probe).  Its last words on stderr (the compiler's
``LLVM ERROR`` or ``error:`` line) and how it ended make the one-line verdict.

Verdicts are kept under ``$FLATCLOUD_CACHE_DIR/builds`` (default
``~/.cache/flatcloud/builds``), one JSON file each, keyed by what decides the
outcome: the driver's identity, the CPU's model and flags, the source's hash
and the options, so a known build costs one file read.  Only outcomes of the
build itself are kept (it survived, the compiler refused it, it died of a
crash signal); a time-out or a kill from outside is tried again next start.

Users: :mod:`flatcloud.server.sim.build_guard` (OpenCL programs) and
:mod:`flatcloud.client.gl_guard` (the viewer's GL compute shaders).

Switches, for both:

* ``FLATCLOUD_FAULT_BUILD`` makes chosen builds "crash" in the child, so the
  fallbacks are tested on every host: a comma-separated list of
  ``FILE[+DEFINE|-DEFINE...][@segv]`` (``automaton.cl-SCALAR_DRAWS``: every
  build of automaton.cl without SCALAR_DRAWS aborts; ``smoke``: the OpenCL
  platforms' smoke test; ``smoothing.glsl+PASS_Z_ATLAS``: one GL pass; ``*``:
  everything);
* ``FLATCLOUD_BUILD_GUARD=0`` builds in the process without a child (for a
  driver known good, or to get a crash's core dump).
"""

from __future__ import annotations

import atexit
import functools
import hashlib
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

FAULT_ENV = "FLATCLOUD_FAULT_BUILD"
GUARD_ENV = "FLATCLOUD_BUILD_GUARD"
CACHE_ENV = "FLATCLOUD_CACHE_DIR"

#: A probe that takes longer than this counts as failed (a hung compiler); the worker is stopped.
CHILD_TIMEOUT_S = 600.0
#: The verdict files' format; a change makes every old verdict unknown.
VERDICT_VERSION = 1
#: How a crashing compiler ends a process; a child ended otherwise (killed from outside, out of memory, a
#: time-out) gets a verdict for this start only, not one kept on disk.
CRASH_SIGNALS = frozenset({signal.SIGABRT, signal.SIGSEGV, signal.SIGILL, signal.SIGBUS, signal.SIGFPE, signal.SIGTRAP})


@dataclass(frozen=True)
class Verdict:
    """Whether a program built and launched once in a child; ``detail`` names the failure in one line."""

    ok: bool
    detail: str = ""
    cached: bool = False


def guard_enabled() -> bool:
    return os.environ.get(GUARD_ENV, "1").strip().lower() not in ("0", "off", "no", "false")


# -- the host and the device, as the verdict key sees them ---------------------------------------------

@functools.cache
def host_cpu() -> dict[str, str]:
    """The CPU's model name, vendor, family/model and flags (from /proc/cpuinfo where there is one)."""
    import platform

    info = {"machine": platform.machine(), "model": platform.processor() or "", "vendor": "", "family": "", "flags": ""}
    try:
        text = Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        return info
    first = text.split("\n\n", 1)[0]
    fields = dict((k.strip(), v.strip()) for k, _, v in (line.partition(":") for line in first.splitlines()) if _)
    info.update(model=fields.get("model name", info["model"]), vendor=fields.get("vendor_id", ""),
                family=f"{fields.get('cpu family', '')}/{fields.get('model', '')}", flags=fields.get("flags", ""))
    return info


def vector_features(flags: str) -> str:
    """The SIMD features among the CPU flags that decide how LLVM compiles: 'avx2 avx512f avx512bw ...'."""
    keep = [f for f in flags.split() if re.fullmatch(r"sse4_2|avx|avx2|fma|avx512\w*|amx\w*", f)]
    return " ".join(keep) or "(none reported)"


# -- fault injection ------------------------------------------------------------------------------------

def injected_fault(filename: str, defined: set[str], spec: str | None = None) -> str | None:
    """'abort' or 'segv' when ``spec`` (default: ``FLATCLOUD_FAULT_BUILD``) names this build (``filename`` with
    the macros ``defined``), else None."""
    spec = (os.environ.get(FAULT_ENV, "") if spec is None else spec).strip()
    if not spec:
        return None
    for entry in (e.strip() for e in spec.split(",")):
        if not entry:
            continue
        entry, _, kind = entry.partition("@")
        parts = re.split(r"(?=[+-])", entry)
        name, conds = parts[0], parts[1:]
        if name not in ("*", filename):
            continue
        if all((c[1:] in defined) == (c[0] == "+") for c in conds if len(c) > 1):
            return "segv" if kind == "segv" else "abort"
    return None


# -- the verdict cache ------------------------------------------------------------------------------------

def cache_dir() -> Path:
    base = os.environ.get(CACHE_ENV) or os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "flatcloud")
    return Path(base) / "builds"


def verdict_key(kind: str, identity: dict, filename: str, source: str, detail: object) -> str:
    """The cache key of one build: ``kind`` ('opencl', 'gl'), the driver's ``identity``, the CPU, the file and
    the hash of its source, and ``detail`` (options, launch sizes: JSON), with the fault switch in force."""
    cpu = host_cpu()
    doc = {"v": VERDICT_VERSION, "kind": kind, "driver": identity, "cpu": [cpu["model"], cpu["vendor"], cpu["family"], cpu["flags"]],
           "file": filename, "source": hashlib.sha256(source.encode()).hexdigest(), "detail": detail,
           "fault": os.environ.get(FAULT_ENV, "")}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def read_verdict(key: str) -> Verdict | None:
    path = cache_dir() / f"{key}.json"
    try:
        doc = json.loads(path.read_text())
        return Verdict(bool(doc["ok"]), str(doc.get("detail", "")), cached=True)
    except (OSError, ValueError, KeyError, TypeError):
        return None                      # absent or unreadable: probe again


def write_verdict(key: str, verdict: Verdict) -> None:
    folder = cache_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".verdict-", suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump({"ok": verdict.ok, "detail": verdict.detail}, f)
        os.replace(tmp, folder / f"{key}.json")
    except OSError:
        pass                             # a read-only cache: the verdict is found again next time


def last_words(stderr: str, returncode: int | None) -> str:
    """One line: the compiler's error (an 'LLVM ERROR' or 'error:' line) and how the child ended."""
    lines = [ln.strip() for ln in stderr.splitlines() if ln.strip()]
    pick = next((ln for ln in reversed(lines) if "LLVM ERROR" in ln), None) or \
        next((ln for ln in lines if re.match(r"(fatal )?error:|\S+:\d+:\d+: error:", ln)), None) or \
        next((ln for ln in reversed(lines) if re.search(r"\berror\b", ln, re.I)), None) or (lines[-1] if lines else "")
    if returncode is None:
        how = "the build failed"
    elif returncode < 0:
        try:
            how = f"the child was killed by {signal.Signals(-returncode).name}"
        except ValueError:
            how = f"the child was killed by signal {-returncode}"
    else:
        how = f"the child exited {returncode}"
    pick = pick[:300]
    return f"{pick} ({how})" if pick else how


class Worker:
    """One child process that probes builds one after another (PoCL's start-up, about a second, is paid
    once); a crash ends it, and the next probe starts a new one.  Requests and answers are JSON lines."""

    def __init__(self, module: str, env: Callable[[Path], dict[str, str]]) -> None:
        self.module = module
        self.tmp = tempfile.TemporaryDirectory(prefix="flatcloud-build-")
        self.folder = Path(self.tmp.name)
        self.stderr = open(self.folder / "stderr", "w+b")
        self.proc = subprocess.Popen([sys.executable, "-m", module], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=self.stderr, env={**os.environ, **env(self.folder)}, text=True, bufsize=1)

    def ask(self, request: dict, timeout: float) -> tuple[bool, str, bool]:
        """(ok, detail, lasting) of one probe; a crash or a time-out ends this worker (``alive`` turns False).
        ``lasting``: the outcome is the build's own (it survived, the compiler refused it, or the compiler
        crashed), not the machine's (a time-out, a kill from outside), so it may be cached."""
        import selectors

        start = self.stderr.tell()
        assert self.proc.stdin is not None and self.proc.stdout is not None
        try:
            self.proc.stdin.write(json.dumps(request) + "\n")
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError):
            pass                           # it died before reading: the answer below reads as a crash
        with selectors.DefaultSelector() as sel:
            sel.register(self.proc.stdout, selectors.EVENT_READ)
            ready = sel.select(timeout)
        if not ready:
            self.close()
            return False, f"building and launching {request['file']} took over {timeout:.0f} s (the child was stopped)", False
        line = self.proc.stdout.readline()
        if line:
            answer = json.loads(line)
            return bool(answer["ok"]), str(answer.get("detail", "")), True
        code = self.proc.wait()
        self.stderr.seek(start)
        words = self.stderr.read().decode(errors="replace")
        self.close()
        return False, last_words(words, code), -code in CRASH_SIGNALS

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        for f in (self.proc.stdin, self.proc.stdout, self.stderr):
            if f is not None:
                try:
                    f.close()
                except OSError:          # a request still buffered for a worker that died: nothing to flush to
                    pass
        self.tmp.cleanup()


_workers: dict[str, Worker] = {}
_workers_lock = threading.Lock()


@atexit.register
def close_workers() -> None:
    with _workers_lock:
        for worker in _workers.values():
            worker.close()
        _workers.clear()


def probe(module: str, key: str, request: dict, env: Callable[[Path], dict[str, str]] = lambda folder: {},
          adopt: Callable[[Path], None] | None = None) -> Verdict:
    """The verdict of ``request`` (it names the build in ``request['file']``): from the cache under ``key``, or
    from ``module``'s worker; ``env(folder)`` sets the worker's environment (``folder`` is its own scratch
    directory), and ``adopt(folder)`` is called after a build that survived (to take over what it left there)."""
    known = read_verdict(key)
    if known is not None:
        return known
    request = {**request, "fault": os.environ.get(FAULT_ENV, "")}
    with _workers_lock:
        worker = _workers.get(module)
        if worker is None or not worker.alive:
            if worker is not None:
                worker.close()
            worker = _workers[module] = Worker(module, env)
        ok, detail, lasting = worker.ask(request, CHILD_TIMEOUT_S)
        if ok and adopt is not None:
            try:
                adopt(worker.folder)
            except OSError:
                pass                     # the parent builds it again; nothing is lost
        if not worker.alive:
            worker.close()
            del _workers[module]
    verdict = Verdict(ok, detail)
    if lasting:
        write_verdict(key, verdict)
    return verdict


def crash_if_injected(request: dict, defined: set[str]) -> None:
    """In a child: abort (or segfault) as a crashing compiler would, when the parent's ``FLATCLOUD_FAULT_BUILD``
    (sent with each request: a worker outlives changes to the parent's environment) names this build."""
    filename = request["file"]
    fault = injected_fault(filename, defined, request.get("fault", ""))
    if fault is None:
        return
    print(f"LLVM ERROR: {filename}: a crash injected by {FAULT_ENV}", file=sys.stderr, flush=True)
    if fault == "segv":
        signal.signal(signal.SIGSEGV, signal.SIG_DFL)
        os.kill(os.getpid(), signal.SIGSEGV)
    os.abort()


def serve(handle: Callable[[dict], dict]) -> None:
    """A worker's loop: one JSON request a line on stdin, ``handle``'s JSON answer a line on stdout, until stdin closes."""
    for line in sys.stdin:
        if line.strip():
            print(json.dumps(handle(json.loads(line))), flush=True)
