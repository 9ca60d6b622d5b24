"""The engine: one config's plant, task and controllers, with their compiled batched rollouts.

`get_engine(cfg)` returns the cached `Engine` of a config. Its metrics rollout is run by the
executor `sim.executor` names, loaded through `registry.EXECUTORS` (a module exposing
`make_metrics_fn(plant, controller, task, cfg)`: "scan" is `closed_loop.py`, "kernel" is
`fused_rollout.py`); its dynamics come from the backend `sim.backend` names (`plant.py`). The
trajectory mode (every sample, for plots) is the scan (`closed_loop.rollout_trajectory`), or
compiled C for the native executor. "auto" in [sim] is resolved once, when the Engine is built
(`auto.resolve`); `engine.cfg` is the resolved config and `engine.resolution` says why.

Precision: an Engine computes in its config's `sim.precision` inside `with engine.precision():`
(a scoped `jax.enable_x64`), which its own entry points enter; no global JAX flag is changed by
constructing or using one. `engine.activate()` is the explicit, process-global switch for code
that traces `metrics_fn` outside those entry points (the compiled search).

Placement: the native executor's rollouts are C on the host CPU, so its Engine's programs run on
the host's CPU device on any host (`engine.device`; `with engine.placement():`, which the entry
points and the search enter: a thread-local `jax.default_device`). On a GPU host they are then
CPU programs with an FFI call, which JAX's cache stores. ALSSA_JAX_NATIVE_ON_DEFAULT_DEVICE=1
keeps them on JAX's default device (GPU programs calling the C through a Python callback).

The shared types (Metrics, Scenario, Trajectory, Task) live in `types.py` and are re-exported.
"""

from __future__ import annotations

import contextlib
import functools
import importlib
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .closed_loop import (MetricSums, accumulate, finish, rollout_metrics,  # noqa: F401
                          rollout_trajectory, zero_sums)
from . import auto
from ._platform import building_for_active, native_on_default_device, trace_platform
from .arguments import batch_gains, check_scenario_type, single_gains
from .cache import enable_compilation_cache
from .config import Config, load_config, to_toml
from .controllers import CONTROLLERS, default_gains, make_controller
from .plant import make_plant
from .registry import EXECUTORS
from .sharding import current_mesh
from .types import (Metrics, Scenario, Task, Trajectory, broadcast_scenario,  # noqa: F401
                    reference_scalars)


def default_scenario(cfg: Config) -> Scenario:
    """The config's scenario, every field filled (no payload: 0 kg), in the current JAX precision."""
    dtype = jnp.zeros(()).dtype
    scalar = lambda x: jnp.asarray(x, dtype)
    return Scenario(jnp.full((6,), cfg.task.initial_position, dtype),
                    jnp.full((6,), cfg.task.initial_velocity, dtype),
                    scalar(cfg.plant.disturbance_amplitude), scalar(cfg.plant.model_scale),
                    disturbance_frequency=scalar(cfg.plant.disturbance_frequency),
                    viscous_friction=scalar(cfg.plant.viscous_friction),
                    coulomb_friction=scalar(cfg.plant.coulomb_friction),
                    payload_mass=scalar(0.0))


def metrics_from_trajectory(e, tau, steady_start: int) -> Metrics:
    """SPEC 4's metrics from a recorded (K, 6) error and torque history (numpy), by the same
    running-sum law as the rollouts (`closed_loop.accumulate`); +inf if any sample is non-finite."""
    e, tau = np.asarray(e), np.asarray(tau)
    sums = zero_sums(np.zeros(e.shape[-1]))
    for k in range(e.shape[0]):
        sums = accumulate(sums, e[k], tau[k], k, steady_start)
    diverged = not (np.all(np.isfinite(e)) and np.all(np.isfinite(tau)))
    out = finish(sums, diverged, e.shape[0], steady_start)
    return out._replace(objective=float(out.objective), diverged=diverged)


def load_executor(name: str):
    """The executor module registered under `name` (it exposes make_metrics_fn)."""
    if name not in EXECUTORS:
        raise ValueError(f"sim.executor: allowed {', '.join(EXECUTORS)}, got {name!r}")
    return importlib.import_module(EXECUTORS[name])


class Engine:
    """The plant, task and controllers of one config, with their compiled batched rollouts.

    `metrics_fn(name)` is the pure batched function (gains (B,), scenarios (B,)) -> Metrics (B,)
    for use inside other compiled code (the search); `evaluate` and `trajectory` are jitted
    entry points, compiled once per batch shape.
    """

    def __init__(self, cfg: Config):
        if not isinstance(cfg, Config):
            raise TypeError(f"Engine: cfg must be a Config (alssa_jax.load_config(path)), "
                            f"got {type(cfg).__name__}")
        enable_compilation_cache()             # before the first compile (cache.py)
        cfg, self.resolution = auto.resolve(cfg)    # "auto" of [sim] fixed once, here (auto.py)
        self.cfg = cfg
        self.x64 = cfg.sim.precision == "float64"
        self.executor = load_executor(cfg.sim.executor)
        with self.precision():
            self.plant = make_plant(cfg)
        self.task = Task.from_config(cfg)
        self.controllers = {name: make_controller(name, cfg) for name in CONTROLLERS}
        self._built = (cfg, self.plant, self.task, dict(self.controllers))   # see `source`
        self._jitted: dict[tuple, Any] = {}
        self.cache: dict[tuple, Any] = {}   # compiled searches (see search.compiled_search)

    def precision(self):
        """Context manager: JAX computes in this engine's precision inside (scoped x64)."""
        return jax.enable_x64(self.x64)

    @property
    def device(self):
        """The device this engine's programs run on: the host's CPU device where the executor's
        rollouts run on the host CPU (native: RUNS_ON_HOST_CPU) and JAX's default device is
        another (a GPU host); None (JAX's default device) otherwise, under a device mesh
        (`sharding.use_devices`), inside `building_for` (compile-only builds), or with
        ALSSA_JAX_NATIVE_ON_DEFAULT_DEVICE=1."""
        if (not getattr(self.executor, "RUNS_ON_HOST_CPU", False) or current_mesh() is not None
                or native_on_default_device() or building_for_active()
                or jax.default_backend() == "cpu"):
            return None
        return jax.devices("cpu")[0]

    @property
    def platform(self) -> str:
        """The platform this engine's programs run on ("cpu", "gpu", ...)."""
        device = self.device
        return device.platform if device is not None else trace_platform()

    def placement(self):
        """Context manager: JAX places (and traces for) this engine's device inside, in this
        thread (a scoped `jax.default_device`; no effect where `device` is None)."""
        device = self.device
        return contextlib.nullcontext() if device is None else jax.default_device(device)

    def _on_device(self, tree):
        """tree's arrays on this engine's device (a user's arrays may be committed to another:
        jit would follow them there); unchanged where `device` is None."""
        device = self.device
        return tree if device is None else jax.device_put(tree, device)

    def activate(self) -> None:
        """Set JAX's process-global x64 flag to this engine's precision (for code that traces
        `metrics_fn` itself; the engine's own methods use the scoped `precision()`)."""
        jax.config.update("jax_enable_x64", self.x64)

    @property
    def dtype(self):
        return jnp.float64 if self.x64 else jnp.float32

    def scenario(self) -> Scenario:
        with self.precision(), self.placement():
            return default_scenario(self.cfg)

    def controller(self, name: str):
        """The Controller called `name`; ValueError listing the allowed names."""
        try:
            return self.controllers[name]
        except (KeyError, TypeError):
            raise ValueError(f"unknown controller {name!r}; allowed: "
                             f"{', '.join(self.controllers)}") from None

    def gains(self, name: str, params=None):
        """Gains pytree for controller `name`: from a dict, a (..., D) vector, or the config default."""
        ctrl = self.controller(name)
        if params is None:
            params = default_gains(name, self.cfg)
        with self.precision():
            if isinstance(params, dict):
                return ctrl.gains({k: jnp.asarray(v, self.dtype) for k, v in params.items()})
            if isinstance(params, ctrl.gains_type):
                return jax.tree_util.tree_map(lambda x: jnp.asarray(x, self.dtype), params)
            return ctrl.gains(jnp.asarray(params, self.dtype))

    def metrics_fn(self, name: str, *, fixed_scenario: Scenario | None = None,
                   fields: tuple[str, ...] | None = None):
        """Pure (gains batch, scenario batch) -> Metrics batch; not jitted. Trace it in this
        engine's precision. Built for the device mesh current now (`sharding.use_devices`).
        fixed_scenario (only where `takes_fixed_scenario`): one rollout's concrete Scenario for
        every rollout, built in; the function is then called with scenarios None.
        fields: the Metrics fields the caller reads (None: all). An executor that takes it (the
        kernel: TAKES_FIELDS) computes only those and returns the others NaN; the others compute
        every field (XLA drops what nobody reads)."""
        extra = {}
        if fixed_scenario is not None:
            if not self.takes_fixed_scenario:
                raise ValueError(f"executor {self.cfg.sim.executor!r} takes no fixed_scenario")
            extra["fixed_scenario"] = fixed_scenario
        if fields is not None and getattr(self.executor, "TAKES_FIELDS", False):
            extra["fields"] = tuple(fields)
        return self.executor.make_metrics_fn(self.plant, self.controller(name), self.task,
                                             self.cfg, mesh=current_mesh(), **extra,
                                             **self._source_arg())

    @property
    def compiler_options(self) -> dict | None:
        """XLA compile options for programs built around this engine's rollouts (the executor's
        COMPILER_OPTIONS: native C asks for no LLVM optimisation of the code around it), or None.
        For CPU programs only (this engine's platform, or the one being built for): on a GPU
        they are unmeasured, and the defaults stay."""
        if self.platform != "cpu":
            return None
        return getattr(self.executor, "COMPILER_OPTIONS", None)

    @property
    def source(self) -> str | None:
        """What this engine's plant, task and controllers were built from: its resolved config's
        content (`engine_key`) less [search] and [report], which none of them reads (a new seed
        or iteration count finds the same rollouts), for executors that find their compiled
        rollouts by it (native: TAKES_SOURCE); None once any of them (or cfg) was replaced on
        the engine."""
        cfg, plant, task, controllers = self._built
        if not (self.cfg is cfg and self.plant is plant and self.task is task
                and self.controllers.keys() == controllers.keys()
                and all(self.controllers[n] is c for n, c in controllers.items())):
            return None
        return engine_key(cfg.replace(search=type(cfg.search)(), report=type(cfg.report)()))

    def _source_arg(self) -> dict:
        """{"source": self.source} for an executor that takes it, else {}."""
        return {"source": self.source} if getattr(self.executor, "TAKES_SOURCE", False) else {}

    @property
    def takes_fixed_scenario(self) -> bool:
        """Whether the executor builds a fixed scenario into its rollout (the kernel does)."""
        return bool(getattr(self.executor, "TAKES_FIXED_SCENARIO", False))

    def _jit(self, kind: str, name: str):
        mesh = current_mesh()
        self.controller(name)                    # a clear error for an unknown name
        key = (kind, name, None if mesh is None else tuple(d.id for d in mesh.devices.flat))
        if key not in self._jitted:
            if kind == "metrics":
                fn = self.metrics_fn(name)
            elif hasattr(self.executor, "make_trajectory_fn"):   # e.g. native: compiled C too
                fn = self.executor.make_trajectory_fn(self.plant, self.controllers[name],
                                                      self.task, self.cfg, **self._source_arg())
            else:
                fn = functools.partial(rollout_trajectory, self.plant, self.controllers[name],
                                       self.task)
            self._jitted[key] = jax.jit(fn, compiler_options=self.compiler_options)
        return self._jitted[key]

    def compile_trajectory(self, name: str) -> None:
        """Compile, without running, controller `name`'s trajectory for the config's gain and
        scenario shapes, so that a later `trajectory(name, ...)` call does not compile (alssa-tune
        does this in a background thread while the search runs)."""
        with self.precision(), self.placement():
            self._jit("trajectory", name).lower(self.gains(name), default_scenario(self.cfg)).compile()

    def evaluate(self, name: str, gains_batch, scenarios: Scenario | None = None) -> Metrics:
        """Metrics for a batch of gains (leading axis B) in one vmapped call.

        scenarios: a batched Scenario (B,), or None for the config's scenario for every rollout;
        a field of one rollout's shape applies to all B (types.broadcast_scenario).
        """
        names = self.controller(name).gain_names
        gains_batch = batch_gains(gains_batch, name, names, where="Engine.evaluate")
        check_scenario_type(scenarios, "Engine.evaluate", "scenarios")
        with self.precision(), self.placement():
            gains = self.gains(name, gains_batch)
            batch = jax.tree_util.tree_leaves(gains)[0].shape[0]
            scenarios = broadcast_scenario(default_scenario(self.cfg) if scenarios is None
                                           else scenarios, batch)
            return self._jit("metrics", name)(*self._on_device((gains, scenarios)))

    def trajectory(self, name: str, params=None, scenario: Scenario | None = None) -> Trajectory:
        """The full trajectory of one rollout (params: a dict, gains NamedTuple or (D,) vector;
        None: the config's gains)."""
        params = single_gains(params, name, self.controller(name).gain_names, where="Engine.trajectory")
        check_scenario_type(scenario, "Engine.trajectory", "scenario")
        with self.precision(), self.placement():
            scenario = default_scenario(self.cfg) if scenario is None else scenario
            return self._jit("trajectory", name)(*self._on_device((self.gains(name, params), scenario)))


_ENGINES: dict[str, Engine] = {}


def engine_key(cfg: Config) -> str:
    """The engine cache's key: the resolved config's content (its TOML less the source line)."""
    return "\n".join(line for line in to_toml(cfg).splitlines()
                     if not line.startswith("# resolved alssa_jax config"))


def get_engine(cfg: Config | str | os.PathLike) -> Engine:
    """The cached Engine for cfg, a Config or the path of a TOML file (same resolved content ->
    same compiled functions; a config with "auto" and the explicit config it resolves to share
    one)."""
    if isinstance(cfg, (str, os.PathLike)):
        cfg = load_config(cfg)
    if not isinstance(cfg, Config):
        raise TypeError(f"get_engine: cfg must be a Config or the path of a TOML file, "
                        f"got {type(cfg).__name__}")
    cfg, _ = auto.resolve(cfg)
    key = engine_key(cfg)
    if key not in _ENGINES:
        _ENGINES[key] = Engine(cfg)
    return _ENGINES[key]
