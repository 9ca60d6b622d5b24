"""Where alssa_jax keeps what a second run reuses: the native C shared objects and JAX's
persistent compilation cache.

Root: $ALSSA_JAX_CACHE, else $XDG_CACHE_HOME/alssa_jax, else ~/.cache/alssa_jax (never inside
the repository). A root that cannot be created or written does not break a run: it warns once and
uses a temporary directory for this process (nothing is then reused by the next run).

JAX's persistent cache (root/jax) stores compiled XLA executables by the hash of their HLO, the
flags and the device, if they took at least MIN_COMPILE_SECONDS to compile; it cannot store one
that holds a Python host callback. On the CPU the search loop's host calls (native C rollouts,
progress bar, stop flag) are XLA FFI calls (`host_ffi`), so it stores the search too; on a CUDA
GPU the progress bar and stop flag are FFI calls as well once `host_ffi`'s check passed there
(else Python callbacks, and the search loop is compiled anew each run). On a GPU,
XLA's kernel cache file (root/jax/xla_gpu_kernel_cache_file) also keeps every compiled kernel,
the one-kernel rollout's Triton kernel included, which the search executable reuses.

Public API
----------
cache_root() -> Path                 the configured root (not created)
writable_dir(name) -> Path           root/name, created; a temporary directory if that fails
enable_compilation_cache() -> Path | None   JAX's persistent cache at root/jax (once a process)
"""

from __future__ import annotations

import atexit
import functools
import os
import shutil
import tempfile
import warnings
from pathlib import Path

# Executables that took less than this to compile are not written (reading costs about as much).
MIN_COMPILE_SECONDS = 0.2


def cache_root() -> Path:
    """$ALSSA_JAX_CACHE, else $XDG_CACHE_HOME/alssa_jax, else ~/.cache/alssa_jax."""
    root = os.environ.get("ALSSA_JAX_CACHE")
    if not root:
        xdg = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        root = os.path.join(xdg, "alssa_jax")
    return Path(root)


_WARNED: set[str] = set()


@functools.lru_cache(maxsize=None)
def _fallback(name: str) -> Path:
    """A temporary directory for `name`, this process's, removed when it exits (atexit)."""
    path = Path(tempfile.mkdtemp(prefix=f"alssa_jax-{name}-"))
    atexit.register(shutil.rmtree, path, ignore_errors=True)
    return path


def writable_dir(name: str) -> Path:
    """cache_root()/name, created if missing; if it cannot be created or written, a temporary
    directory of this process (with one warning a process)."""
    path = cache_root() / name
    try:
        path.mkdir(parents=True, exist_ok=True)
        if os.access(path, os.W_OK | os.X_OK):
            return path
        problem = "not writable"
    except OSError as exc:
        problem = exc.strerror or str(exc)
    if "warned" not in _WARNED:
        _WARNED.add("warned")
        warnings.warn(f"alssa_jax: cache directory {cache_root()} cannot be used ({problem}); "
                      f"compiled code is kept in a temporary directory and not reused by the next "
                      f"run (set ALSSA_JAX_CACHE to a writable directory)", stacklevel=2)
    return _fallback(name)


_ENABLED: list[Path | None] = []


def enable_compilation_cache() -> Path | None:
    """Point JAX's persistent compilation cache at cache_root()/jax, once a process; returns the
    directory, or None where the user configured another one (theirs is kept) or none is usable."""
    if _ENABLED:
        return _ENABLED[0]
    import jax

    directory = None
    if not jax.config.jax_compilation_cache_dir:
        candidate = writable_dir("jax")
        if candidate.parent == cache_root():        # not the temporary fallback: worth keeping
            directory = candidate
            jax.config.update("jax_compilation_cache_dir", str(directory))
            jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
            # XLA:GPU's kernel cache file too (jax's default keeps only the autotune cache): the
            # one-kernel rollout's Triton compile goes through XLA's kernel reuse cache, so a
            # second run skips it even for a search whose executable JAX cannot store (one with
            # Python host callbacks: host_ffi). No effect on a CPU.
            jax.config.update("jax_persistent_cache_enable_xla_caches", "all")
    _ENABLED.append(directory)
    return directory


__all__ = ["cache_root", "writable_dir", "enable_compilation_cache", "MIN_COMPILE_SECONDS"]
