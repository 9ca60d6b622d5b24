"""XLA flags that must be in place before JAX initialises its backends.

MJX's vmapped kinematics on XLA:CPU is dominated by small gathers and scalar maths that the
default (strict IEEE) CPU pipeline does not vectorise. Fast-math with NaN/Inf/division/function
semantics *honoured* lets XLA vectorise them while keeping NaN and Inf meaningful (divergent
rollouts must still read as non-finite). Measured here: a vmapped batch of 30 IRB120 rollouts goes
from ~1.1 ms to ~9 µs per arm-step (>100x). The flags only touch the CPU backend; GPU runs ignore
them. Set ALSSA_JAX_NO_XLA_FLAGS=1 to leave XLA_FLAGS untouched.
"""

from __future__ import annotations

import os
import sys
import warnings

CPU_FAST_MATH_FLAGS = (
    "--xla_cpu_enable_fast_math=true",
    "--xla_cpu_fast_math_honor_nans=true",
    "--xla_cpu_fast_math_honor_infs=true",
    "--xla_cpu_fast_math_honor_functions=true",
    "--xla_cpu_fast_math_honor_division=true",
)


def set_xla_flags() -> bool:
    """Append the CPU fast-math flags to XLA_FLAGS unless the user set them. Returns True if set."""
    if os.environ.get("ALSSA_JAX_NO_XLA_FLAGS"):
        return False
    current = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_enable_fast_math" in current:
        return False
    if "jax" in sys.modules and getattr(sys.modules["jax"], "_src", None) is not None:
        try:
            from jax._src import xla_bridge

            if xla_bridge._backends:  # backends already initialised: too late to take effect
                warnings.warn(
                    "alssa_jax: JAX was initialised before alssa_jax was imported, so the CPU "
                    "fast-math XLA flags are not active (MJX on CPU will be ~100x slower). "
                    "Import alssa_jax first, or set XLA_FLAGS yourself.",
                    stacklevel=3,
                )
                return False
        except Exception:  # pragma: no cover - private API moved
            pass
    os.environ["XLA_FLAGS"] = " ".join([current, *CPU_FAST_MATH_FLAGS]).strip()
    return True
