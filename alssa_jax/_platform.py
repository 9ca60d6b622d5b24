"""XLA flags that must be in place before JAX initialises its backends.

MJX's vmapped kinematics on XLA:CPU is dominated by small gathers and scalar maths that the
default (strict IEEE) CPU pipeline does not vectorise. Fast-math with NaN/Inf/division/function
semantics *honoured* lets XLA vectorise them while keeping NaN and Inf meaningful (divergent
rollouts must still read as non-finite). Measured here: a vmapped batch of 30 IRB120 rollouts goes
from ~1.1 ms to ~9 µs per arm-step (>100x).

On the jaxlib versions it was measured with, XLA:CPU's loop emitters replace its MLIR fusion
emitters: the scan rollout compiles 18-30 % faster and runs 8-15 % faster (batch 30, 1 s;
benchmarks/results/rollouts-emitters-*-cpu.json). Other versions do not get the flag: XLA aborts
the process on a flag it does not know.

On a GPU, LLVM's FMA contraction for XLA's NVPTX code (GPU_FMA_FLAG: the one-kernel rollout 16-20 %
faster on an H100); the CPU flags do not touch the GPU backend. Set ALSSA_JAX_NO_XLA_FLAGS=1 to
leave XLA_FLAGS untouched.

trace_platform() is the platform programs are built for: JAX's default one, that of the device
`jax.default_device` names in this thread, or inside `building_for("gpu")` the one named (to trace
and compile a GPU's program on a host without one, as benchmarks/gpu_compile_only.py does). The
choices made at trace time (auto.resolve, the chain output assembly, the kernel's interpreter)
read it.
"""

from __future__ import annotations

import contextlib
import contextvars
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

LOOP_EMITTERS_FLAG = "--xla_cpu_use_fusion_emitters=false"
LOOP_EMITTERS_JAXLIB = ((0, 10), (0, 11))   # measured on these jaxlib (major, minor): [from, to)


def _jaxlib_minor() -> tuple[int, int] | None:
    """The installed jaxlib's (major, minor), read from jaxlib/version.py without importing jaxlib
    (nor importlib.metadata, 25 ms); None if it cannot be read."""
    import importlib.util
    import re

    try:
        folders = getattr(importlib.util.find_spec("jaxlib"), "submodule_search_locations", None)
        for folder in folders or []:
            with open(os.path.join(folder, "version.py"), encoding="utf-8") as f:
                found = re.search(r'^_version\s*=\s*"(\d+)\.(\d+)\.', f.read(), re.MULTILINE)
            if found:
                return int(found.group(1)), int(found.group(2))
    except (ImportError, OSError, ValueError):
        pass
    return None


def _jaxlib_in(bounds: tuple[tuple[int, int], tuple[int, int]]) -> bool:
    """Whether the installed jaxlib's (major, minor) lies in bounds = [from, to); False unknown."""
    version = _jaxlib_minor()
    return version is not None and bounds[0] <= version < bounds[1]


def cpu_flags(current: str) -> list[str]:
    """The flags set_xla_flags appends to XLA_FLAGS = current (empty if the user set fast-math)."""
    if "xla_cpu_enable_fast_math" in current:
        return []
    flags = list(CPU_FAST_MATH_FLAGS)
    if "xla_cpu_use_fusion_emitters" not in current and _jaxlib_in(LOOP_EMITTERS_JAXLIB):
        flags.append(LOOP_EMITTERS_FLAG)
    return flags


# LLVM's FMA contraction in XLA's NVPTX code generation (its GPU kernels, the one-kernel rollout's
# Triton code included; XLA's CPU code contracts already). On one H100 (2026-12-22, side by side
# in one call, rollouts-gpu-pallas{,-fma2}-gpu.json) the float32 kernel's step went 8.1 -> 6.5 us at
# batch 30 and 16.7 -> 14.4 us at 65 536 (3.9e9 -> 4.6e9 arm-steps/s), J against the numpy loop
# 8.1e-7 relative (7.2e-7 without). XLA hands the option to LLVM, which ends the process on one it
# does not know (jaxlib 0.12.1's CPU build: "xla: Unknown command line argument
# '-nvptx-fma-level=2'", exit 1): only the jaxlib versions it ran with get it.
GPU_FMA_FLAG = "--xla_backend_extra_options=-nvptx-fma-level=2"
GPU_FMA_JAXLIB = ((0, 10), (0, 12))   # run with 0.10.2 and 0.11.2 (the H100); 0.12.1 ends: [from, to)


def gpu_flags(current: str) -> list[str]:
    """The GPU flags set_xla_flags appends to XLA_FLAGS = current (none over the user's own
    backend extra options, none on a jaxlib outside GPU_FMA_JAXLIB)."""
    if "xla_backend_extra_options" in current or not _jaxlib_in(GPU_FMA_JAXLIB):
        return []
    return [GPU_FMA_FLAG]


def set_xla_flags() -> bool:
    """Append cpu_flags() (unless the user set fast-math) and gpu_flags() to XLA_FLAGS. Returns
    True if any was set."""
    if os.environ.get("ALSSA_JAX_NO_XLA_FLAGS"):
        return False
    current = os.environ.get("XLA_FLAGS", "")
    flags = cpu_flags(current) + gpu_flags(current)
    if not flags:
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
    os.environ["XLA_FLAGS"] = " ".join([current, *flags]).strip()
    return True


def cpu_name() -> str:
    """The host CPU's model name from /proc/cpuinfo (e.g. "AMD EPYC ..."), or "" where unknown;
    written into every record so that a timing names the CPU that gave it."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""


_BUILDING_FOR: contextvars.ContextVar[str | None] = contextvars.ContextVar("alssa_jax_building_for",
                                                                          default=None)


def trace_platform() -> str:
    """The platform programs traced now are built for: "cpu", "gpu", ... (`building_for`'s, else
    that of the device `jax.default_device` names in this thread, else jax.default_backend(), which
    initialises JAX's backends). So on a GPU host, work inside `jax.default_device(cpu)` resolves
    and traces for the CPU it runs on."""
    named = _BUILDING_FOR.get()
    if named is not None:
        return named
    import jax

    device = jax.config.jax_default_device
    if device is not None:
        name = device if isinstance(device, str) else getattr(device, "platform", None)
        if isinstance(name, str):
            name = name.lower()
            return "gpu" if name in ("cuda", "rocm") else name
    return jax.default_backend()


def host_cores() -> int:
    """The CPU cores this process may run on (its affinity mask, else os.cpu_count())."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def native_on_default_device() -> bool:
    """ALSSA_JAX_NATIVE_ON_DEFAULT_DEVICE=1: native programs stay on JAX's default device (GPU
    programs calling the C through a Python callback), as before Engine.placement."""
    return os.environ.get("ALSSA_JAX_NATIVE_ON_DEFAULT_DEVICE") == "1"


def building_for_active() -> bool:
    """Whether this thread is inside `building_for` (a named platform, not JAX's)."""
    return _BUILDING_FOR.get() is not None


@contextlib.contextmanager
def building_for(platform: str):
    """Inside: trace_platform() is `platform` ("cpu" or "gpu"). Trace functions created inside
    (JAX's trace cache does not know of this), then lower them for that platform."""
    if platform not in ("cpu", "gpu"):
        raise ValueError(f"building_for: allowed cpu or gpu, got {platform!r}")
    token = _BUILDING_FOR.set(platform)
    try:
        with abstract_gpu() if platform == "gpu" else contextlib.nullcontext():
            yield
    finally:
        _BUILDING_FOR.reset(token)


# the GPU that compile-only builds target: Pallas' Triton lowering reads the architecture from it
BUILD_GPU_KIND = "NVIDIA H100"


def abstract_gpu():
    """A context for lowering GPU programs on a host without one. From JAX 0.11, Pallas' Triton
    lowering asks the default device for its architecture and fails on a CPU host unless an
    abstract mesh names a GPU; earlier JAX has no abstract device (then: nothing to do)."""
    import jax

    abstract_device = getattr(jax.sharding, "AbstractDevice", None)
    if abstract_device is None or jax.default_backend() == "gpu":
        return contextlib.nullcontext()
    mesh = jax.sharding.AbstractMesh((), (), abstract_device=abstract_device(
        device_kind=BUILD_GPU_KIND, num_cores=None, platform="gpu"))
    return jax.sharding.use_abstract_mesh(mesh)
