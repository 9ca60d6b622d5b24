"""The host's C compiler and the shared objects it builds into the cache, for the compiled C
rollout (`native_rollout`) and the XLA FFI host bridge (`host_ffi`).

compiler() -> str                    $CC, else cc / gcc / clang on PATH; ConfigError if none
compile_c(source, include_dirs=()) -> (path, seconds)   built once into cache_dir(), atomically
toolchain_works() -> bool            whether an OpenMP shared object builds here (a cached probe)
stop_builds()                        kill the builds in flight (at exit, on Ctrl-C)
cache_dir() -> Path                  cache.cache_root() / "native"
"""

from __future__ import annotations

import atexit
import contextlib
import functools
import hashlib
import os
import shutil
import signal
import subprocess
import tempfile
import threading
import time
from pathlib import Path

from .cache import writable_dir
from .config import ConfigError

# -O2 and the host's vector units; no -ffast-math (NaN/Inf honoured); FMA contraction on, as XLA's
# CPU code contracts too: against the scan rollout, float32 J agreed to a median 0 and at most 1.8e-7
# relative with it (3.7e-7 and 7e-8 without), float64 to 3.5e-16 either way (16 gain sets, 2 s, the
# paper's plant), and a float32 step ran 5-6 % faster (2-core AMD EPYC, 2026-12-18, measured once;
# whole runs side by side: second-run-fma-ab-cpu.json). -O2, not -O3: the lanes are explicit vector types, so
# -O3's extra loop vectorising and unrolling buys nothing; on the 2-core AMD EPYC (gcc 12) the
# paper's float32 search C built in 2.8 s against 3.9 s and ran 21.1 against 21.8 ms a call (30
# rollouts, 10 s), float64 and the scalar trajectories equal, outputs bit-identical.
CFLAGS = ("-O2", "-march=native", "-fopenmp", "-fPIC", "-shared", "-fno-math-errno",
          "-ffp-contract=fast", "-std=gnu11")


def compiler() -> str:
    """The C compiler: $CC, else the first of cc, gcc, clang on PATH; ConfigError if none."""
    env = os.environ.get("CC")
    candidates = [env] if env else ["cc", "gcc", "clang"]
    for c in candidates:
        path = shutil.which(c)
        if path:
            return path
    raise ConfigError("sim.executor = 'native' needs a C compiler: "
                      + (f"CC={env!r} is not on PATH" if env else "none of cc, gcc, clang is on PATH")
                      + " (install one, set CC, or use sim.executor = 'scan')")


@functools.lru_cache(maxsize=None)
def compiler_version(cc: str) -> str:
    """The first line of `cc --version` ("" if it cannot be run)."""
    try:
        lines = subprocess.run([cc, "--version"], capture_output=True, text=True,
                               timeout=30).stdout.splitlines()
    except (OSError, subprocess.SubprocessError):
        lines = []
    return lines[0] if lines else ""


def cache_dir() -> Path:
    """cache.cache_root() / "native", created ($ALSSA_JAX_CACHE, else $XDG_CACHE_HOME/alssa_jax,
    else ~/.cache/alssa_jax); a temporary directory, with one warning, if it is not writable."""
    return writable_dir("native")


@functools.lru_cache(maxsize=None)
def _toolchain_id(cc: str) -> str:
    """What besides the source decides the binary: compiler version, flags, the host's CPU."""
    cpu = ""
    try:
        with open("/proc/cpuinfo") as f:
            cpu = "".join(l for l in f if l.startswith(("model name", "flags")))[:4096]
    except OSError:
        pass
    return "\n".join([cc, compiler_version(cc), " ".join(CFLAGS), cpu])


_BUILD_PREFIX = ".build-"         # cache_dir()/.build-<pid>-*: one C build in flight
_BUILDS: dict[int, tuple[subprocess.Popen, Path]] = {}   # the builds in flight, by id(process)
_BUILDS_LOCK = threading.Lock()
_STOPPED = False                  # stop_builds ran: the process is exiting


def _kill_build(proc: subprocess.Popen) -> None:
    """SIGKILL to the build's session: cc and its cc1 / as / ld (gone already: nothing to do)."""
    with contextlib.suppress(OSError):
        os.killpg(proc.pid, signal.SIGKILL)


def stop_builds() -> None:
    """Kill the C compilers still running and remove their build folders: at exit (atexit) and
    before alssa-tune's hard exit on Ctrl-C, so that an interrupted run leaves no compiler
    running on and nothing half-built in the cache."""
    global _STOPPED
    with _BUILDS_LOCK:
        _STOPPED = True                              # and no new build starts
        builds = list(_BUILDS.values())
        _BUILDS.clear()
    for proc, tmp in builds:
        _kill_build(proc)
        with contextlib.suppress(subprocess.SubprocessError, OSError):
            proc.wait(timeout=1)
        shutil.rmtree(tmp, ignore_errors=True)


atexit.register(stop_builds)


def _sweep_stale_builds(directory: Path) -> None:
    """Remove the build folders of processes that are gone (killed before they could clean up)."""
    for entry in directory.glob(f"{_BUILD_PREFIX}*"):
        pid = entry.name[len(_BUILD_PREFIX):].split("-", 1)[0]
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            shutil.rmtree(entry, ignore_errors=True)
        except OSError:
            pass                                     # alive (another user's): leave it


def compile_c(source: str, include_dirs: tuple[str, ...] = (), *,
              name: str = "rollout") -> tuple[Path, float]:
    """The shared object of `source` (built with CFLAGS and `-I` each of include_dirs), compiled
    into cache_dir() unless already there: whole or not at all, the build killed by stop_builds.
    A source that includes headers from include_dirs names their content (e.g. a hash in a
    comment): the cache key is the toolchain and the source. The files are <name>-<key>.so / .c.

    Returns (path, seconds spent compiling; 0.0 for a cache hit).
    """
    cc = compiler()
    includes = [arg for d in include_dirs for arg in ("-I", str(d))]
    key = hashlib.sha256("\n".join([_toolchain_id(cc), *includes, source]).encode()).hexdigest()[:32]
    directory = cache_dir()
    so = directory / f"{name}-{key}.so"
    if so.exists():
        return so, 0.0
    directory.mkdir(parents=True, exist_ok=True)
    _sweep_stale_builds(directory)
    if _STOPPED:
        raise RuntimeError("C build: the process is exiting; no new C build")
    start = time.perf_counter()
    tmp = Path(tempfile.mkdtemp(prefix=f"{_BUILD_PREFIX}{os.getpid()}-", dir=directory))
    try:
        src = tmp / "rollout.c"
        src.write_text(source)
        out = tmp / "rollout.so"
        # its own session: a Ctrl-C reaches alssa-tune alone, which then stops the build itself
        proc = subprocess.Popen([cc, *CFLAGS, *includes, "-o", str(out), str(src), "-lm"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                start_new_session=True)
        with _BUILDS_LOCK:
            _BUILDS[id(proc)] = (proc, tmp)
            if _STOPPED:                             # exiting: this build is not wanted
                _kill_build(proc)
        try:
            stdout, stderr = proc.communicate()
        except BaseException:                        # e.g. KeyboardInterrupt in a library call
            _kill_build(proc)
            proc.wait()
            raise
        finally:
            with _BUILDS_LOCK:
                _BUILDS.pop(id(proc), None)
        if proc.returncode != 0:
            tail = (stderr or stdout).strip().splitlines()[-5:]
            raise RuntimeError(f"C build: {cc} failed ({proc.returncode}): " + " | ".join(tail))
        (directory / f"{name}-{key}.c").write_text(source)
        os.replace(out, so)                      # atomic: concurrent builders agree
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return so, time.perf_counter() - start


_PROBE = """#include <math.h>
#include <omp.h>
int alssa_probe(double x) {
    int n = 0;
    #pragma omp parallel reduction(+:n)
    n += (int)floor(x);
    return n;
}
"""


def toolchain_works() -> bool:
    """Whether compiler() builds an OpenMP shared object with CFLAGS here: a tiny probe, compiled
    once into the cache (a later call is a file lookup). False instead of an error."""
    try:
        compile_c(_PROBE)
    except (ConfigError, RuntimeError, OSError):
        return False
    return True


__all__ = ["compiler", "compiler_version", "compile_c", "toolchain_works", "stop_builds", "cache_dir",
           "CFLAGS"]
