"""`sim.backend`, `sim.executor` and `sim.precision` = "auto": the fastest validated path here.

    GPU (jax.default_backend() == "gpu"): backend chain, float32 for the search, executor
        kernel (the one-kernel rollout); but native (compiled C on the host's cores) when the
        host has a C compiler and the search's rollouts an iteration fit one round of its vector
        lanes (`native_fits_one_round`: e.g. the paper's 30 on 16 cores x 16 float32 lanes);
    CPU with a C compiler: chain + native (compiled C from the jaxpr) in float32 (a vector call
        runs twice the rollouts of float64: on a 2-core AVX-512 CPU, batch 30 over 10 s, 1.9e7
        against 9.9e6 arm-steps/s; the paper's search 7.3 s against 14.8 s);
    CPU without one: chain + scan in float32.

An explicit value always wins and constrains the rest (e.g. backend = "mjx" keeps the scan
executor; the kernel and native executors need the chain backend). Gradient refinement
(search.refine_steps > 0) needs a differentiable executor, so auto then picks the scan.

Every executor of the chain backend searches in float32 (within ~1e-6 of float64's J; the search's
random draws are in its precision, so a float32 and a float64 search of one seed are different
searches) and the final evaluation (the three trajectories, tables and figures) always runs in
float64:
`evaluation_config` is the resolved config with precision float64 and the native executor
(compiled C on the host CPU) when the search ran native C, or ran the one-kernel rollout on a GPU
host with a C compiler; otherwise the scan executor.

Why native beats the kernel at a small batch on a GPU host (measured on one H100's 16-core host,
benchmarks/results/gpu-2026-12-22-h100: the paper's search 5.4 s native, 31.6 s on the kernel;
the model below predicted it from records of other machines): one kernel step is latency-bound,
6.5 us at batch 30 on an H100 (../shared/gpu-records/2026-12-15-h100), whatever the batch up to
about a thousand; one round of the native C over the host's lanes takes 1.2-1.4 us (AVX2, 8 float32
lanes, 2-core AMD EPYC: 2 to 16 rollouts a step in 1.23-1.37 us, 30 in 2.41 us = two rounds;
benchmarks/results/rollouts-native-lanes8-cpu.json) and about 1.5 us (AVX-512, 16 lanes, 2-core
Intel Xeon: the paper's search, 30 rollouts in one round, 7.3 s for 5e6 steps; measured once, no
record; native_rollout.ROUND_US), so a batch that fits one round (rollouts <= lanes x cores) steps
four to five times faster on the host, and a larger batch goes to the GPU, whose step time
stays flat while the host's grows by a round every lanes x cores rollouts. A round costs about
the same at any width (latency-bound): 1.2 us scalar, 1.2-1.3 us at 4 lanes (libmvec's SSE4
variant), 1.7 us at 2 (no 2-lane float32 variant: libm lane by lane);
rollouts-native-lanes{0,2,4}-cpu.json.

Public API
----------
resolve(cfg) -> (Config, Resolution)   cfg with every "auto" of [sim] replaced; why
native_rounds(cfg, precision)          (rollouts, one round's size, rounds a native step takes)
native_step_us(cfg, precision)         the model's microseconds of a native search step here
native_fits_one_round(cfg, precision)  (rollouts, one round of the host's lanes x cores, fits)
evaluation_config(cfg) -> Config       the resolved config of the float64 final evaluation
host_only(cfg) -> str | None           why the run needs no accelerator backend (alssa-tune
                                       then starts only JAX's CPU one), or None
accelerator_plugins() -> tuple[str]    the PJRT plugins JAX would start (e.g. xla_cuda12)
platform() -> str                      jax.default_backend() (the query tests monkeypatch)
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass

from ._platform import host_cores
from .config import AUTO, Config, ConfigError

GPU_PLATFORMS = ("gpu", "cuda", "rocm")


@dataclass(frozen=True)
class Resolution:
    """The [sim] choice a run uses and why (written to result.json as "resolved")."""
    backend: str
    executor: str
    precision: str
    reason: str

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)

    def line(self) -> str:
        """One line for the start of alssa-tune's output."""
        return (f"sim: backend = {self.backend}, executor = {self.executor}, "
                f"precision = {self.precision} ({self.reason})")


def platform() -> str:
    """The platform the config is resolved for: "cpu", "gpu", "tpu" (_platform.trace_platform:
    JAX's default one, which initialises JAX's backends, unless building for another)."""
    from ._platform import trace_platform

    return trace_platform()


def _c_compiler() -> str | None:
    """The C compiler the native executor would use, or None."""
    from .native_rollout import compiler

    try:
        return compiler()
    except ConfigError:
        return None


def _c_toolchain_works() -> bool:
    """A C compiler that builds the native executor's OpenMP shared objects here (False when
    there is none: toolchain_works answers that too)."""
    from .native_rollout import toolchain_works

    return toolchain_works()


def native_lanes(precision: str, rollouts: int | None = None) -> int:
    """Rollouts one native vector call runs in `precision` here (0: scalar C): for `rollouts` a
    step on this host's cores, the width native_rollout.lanes_for picks for them."""
    import numpy as np

    from .native_rollout import lanes_for

    try:
        return lanes_for(np.float32 if precision == "float32" else np.float64, rollouts=rollouts,
                         cores=host_cores())
    except ConfigError:
        return 0


def native_rounds(cfg: Config, precision: str) -> tuple[int, int, int]:
    """(rollouts an iteration, rollouts one round of native C holds here = vector lanes x cores
    (0: no vector lanes), rounds a step takes: its vector calls, or scalar rollouts, over the
    cores). The model of auto's GPU-host choice and of alssa-tune's first-line estimate."""
    from .native_rollout import rounds

    rollouts, cores = cfg.rollouts_per_iteration(), host_cores()
    lanes = native_lanes(precision, rollouts)
    return rollouts, lanes * cores, rounds(rollouts, lanes, cores)


def native_step_us(cfg: Config, precision: str) -> float:
    """The model's microseconds of one native search step here (native_rollout.step_us)."""
    from .native_rollout import step_us

    rollouts = cfg.rollouts_per_iteration()
    return step_us(precision, rollouts, native_lanes(precision, rollouts), host_cores())


def native_fits_one_round(cfg: Config, precision: str) -> tuple[int, int, bool]:
    """(rollouts an iteration, rollouts one round of native C holds here = vector lanes x
    cores, whether they fit): where they do, on a GPU host, auto picks native (module doc)."""
    rollouts, round_size, rounds = native_rounds(cfg, precision)
    return rollouts, round_size, round_size > 0 and rounds == 1


def _search_precision(sim, backend: str) -> str:
    """The search's precision: sim.precision, or for "auto" float32 on the chain backend (every
    executor of it is validated there), float64 otherwise."""
    if sim.precision != AUTO:
        return sim.precision
    return "float32" if backend == "chain" else "float64"


def _native_on_gpu_host(cfg: Config, precision: str) -> tuple[bool, str]:
    """(whether auto searches in native C on a GPU host, why): native where the search's
    rollouts an iteration fit one round of compiled C here and a C compiler builds it, the why
    then saying so; else the kernel, the why a parenthesised note ("" in a compile-only build,
    which builds the GPU's program, not this host's)."""
    from ._platform import building_for_active

    rollouts, round_size, fits = native_fits_one_round(cfg, precision)
    if building_for_active():
        return False, ""
    if round_size == 0:
        return False, " (no vector lanes here for the native path)"
    if not fits:
        return False, (f" ({rollouts} rollouts an iteration, more than one round of compiled C on "
                       f"this host's cores holds: {round_size})")
    if not _c_toolchain_works():
        return False, " (no C compiler here that builds the native path)"
    cores = host_cores()
    return True, (f"{rollouts} rollouts an iteration fit one round of compiled C on this host's "
                  f"{cores} cores x {round_size // cores} lanes")


def accelerator_plugins() -> tuple[str, ...]:
    """The PJRT plugin modules JAX would load beside its CPU backend when it starts (the
    `jax_plugins` namespace modules and entry points, e.g. "xla_cuda12"), found without starting
    any backend; () on a CPU-only install."""
    import pkgutil
    from importlib.metadata import entry_points

    names = set()
    try:
        import jax_plugins
        names.update(name for _, name, _ in pkgutil.iter_modules(jax_plugins.__path__))
    except ImportError:
        pass
    try:
        names.update(ep.value.rsplit(".", 1)[-1] for ep in entry_points(group="jax_plugins"))
    except Exception:  # pragma: no cover - a broken distribution's metadata
        pass
    return tuple(sorted(names))


def _backends_started() -> bool:
    """Whether JAX has started its backends in this process (True where it cannot tell)."""
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge._backends)
    except Exception:  # pragma: no cover - private API moved
        return True


def host_only(cfg: Config) -> str | None:
    """Why this run needs none of JAX's accelerator backends (alssa-tune then starts only the
    CPU one: jax_platforms = "cpu"), or None.

    A search in native C runs every program of the run on the host CPU (Engine.device), the
    float64 evaluation included: sim.executor = "native", or "auto" where the search's rollouts
    an iteration fit one round of compiled C here (what `resolve` picks on a GPU host). Starting
    CUDA would only cost time (the driver, the client, its memory pool). None where an
    accelerator plugin is not installed (nothing to skip), JAX_PLATFORMS / jax_platforms is set
    (the user chose), JAX's backends have started, search.devices != 1, the search refines by
    gradient, a compile-only build is on, or ALSSA_JAX_NATIVE_ON_DEFAULT_DEVICE=1."""
    import jax

    from ._platform import building_for_active, native_on_default_device

    sim = cfg.sim
    if (jax.config.jax_platforms or os.environ.get("JAX_PLATFORMS") or native_on_default_device()
            or cfg.search.devices != 1 or cfg.search.refine_steps > 0
            or sim.backend not in (AUTO, "chain") or sim.executor not in (AUTO, "native")
            or building_for_active()):
        return None
    plugins = accelerator_plugins()
    if not plugins or _backends_started():
        return None
    why = "sim.executor = native"
    if sim.executor == AUTO:
        native, why = _native_on_gpu_host(cfg, _search_precision(sim, "chain"))
        if not native:
            return None
    return (f"{why}: every program runs on the host CPU, so JAX's accelerator plugins "
            f"({', '.join(plugins)}) are not started (JAX_PLATFORMS=cuda,cpu starts them; "
            f"sim.executor = \"kernel\" searches on the GPU)")


def resolve(cfg: Config) -> tuple[Config, Resolution]:
    """cfg with sim.backend / executor / precision "auto" replaced by this host's fastest
    validated choice (explicit values kept), and the Resolution saying what and why."""
    sim = cfg.sim
    wanted = (sim.backend, sim.executor, sim.precision)
    if AUTO not in wanted:
        return cfg, Resolution(*wanted, "explicit")
    on_gpu = platform() in GPU_PLATFORMS
    why = []
    backend = sim.backend if sim.backend != AUTO else "chain"
    executor = sim.executor
    if executor == AUTO:
        if cfg.search.refine_steps > 0:
            executor = "scan"
            why.append("search.refine_steps > 0 needs the differentiable scan executor")
        elif backend != "chain":
            executor = "scan"
            why.append(f"backend {backend} runs only on the scan executor")
        elif on_gpu:
            native, said = _native_on_gpu_host(cfg, _search_precision(sim, backend))
            executor = "native" if native else "kernel"
            why.append(f"GPU host, {said}: estimated faster than the latency-bound kernel at this "
                       f"batch (sim.executor = \"kernel\" for the GPU)" if native
                       else "GPU: the one-kernel rollout" + said)
        else:
            cc = _c_compiler()
            executor = "native" if cc else "scan"
            why.append(f"CPU with a C compiler ({cc}): compiled C rollout" if cc
                       else "CPU without a C compiler (cc, gcc, clang, $CC): lax.scan rollout")
    precision = _search_precision(sim, backend)
    if sim.precision == AUTO:
        why.append("float32 search, float64 final evaluation" if precision == "float32"
                   else f"{backend} is validated in float64")
    explicit = [f"{k} = {v}" for k, v in zip(("backend", "executor", "precision"), wanted) if v != AUTO]
    if explicit:
        why.append("explicit " + ", ".join(explicit))
    resolved = cfg.replace(sim=dataclasses.replace(sim, backend=backend, executor=executor,
                                                   precision=precision))
    return resolved, Resolution(backend, executor, precision, "; ".join(why))


def evaluation_config(cfg: Config) -> Config:
    """The resolved config the final evaluation runs: float64; the native executor kept (its
    trajectory mode is compiled C too); after a one-kernel search on a GPU host with a C
    compiler, native too (the trajectories are single rollouts: on the host CPU in compiled C
    each is milliseconds, where a float64 scan on the GPU is latency-bound, ~50 us a step, and
    compiles for seconds); otherwise the scan (the trajectory mode of kernel/scan)."""
    cfg, _ = resolve(cfg)
    native = cfg.sim.executor == "native" or (
        cfg.sim.executor == "kernel" and cfg.sim.backend == "chain"
        and platform() in GPU_PLATFORMS and _c_toolchain_works())
    executor = "native" if native else "scan"
    if (cfg.sim.precision, cfg.sim.executor) == ("float64", executor):
        return cfg
    return cfg.replace(sim=dataclasses.replace(cfg.sim, precision="float64", executor=executor))


__all__ = ["Resolution", "resolve", "evaluation_config", "platform", "GPU_PLATFORMS",
           "native_rounds", "native_step_us", "native_fits_one_round", "native_lanes",
           "host_cores", "accelerator_plugins", "host_only"]
