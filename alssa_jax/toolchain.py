"""The host's C compiler, shared by the compiled C rollout (`native_rollout`) and the XLA FFI host
bridge (`host_ffi`)."""

from __future__ import annotations

import functools
import os
import shutil
import subprocess

from .config import ConfigError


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


__all__ = ["compiler", "compiler_version"]
