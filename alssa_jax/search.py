"""The gain search: `vmap` over K seeds of `optimizer.minimize` (T iterations of ask -> batched
rollouts -> tell, one compiled `lax.while_loop`).

K independent runs (seeds) share each iteration's batch: the K x N candidates are evaluated as one
batch of metrics-only rollouts, the optimiser states are vmapped over K. Progress reaches the host
from inside the compiled loop through a host call (`alssa_jax.host_ffi`: an XLA FFI call where it can
be, else `jax.debug.callback`); a host stop flag (`run_search(stop=)`)
is read after every iteration and ends the loop early.
"""

from __future__ import annotations

import sys
import threading
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import optimizer as opt
from .config import MAX_RUNS, MAX_SEED, Config
from .registry import MIN_POPULATION, OPTIMIZER_NAMES
from .rollout import Engine
from .objective import (fitness_fn, max_torque_of, metric_fields, scenario_metrics, search_bounds,
                        search_objective, weights_of)
from .refine import RefineResult, refine_gains
from .sharding import current_mesh
from .stats import iterations_to_within


class SearchResult(NamedTuple):
    """numpy results of K runs. D = number of gains, T = iterations done (< the configured
    iterations when `interrupted`: the history is truncated to the iterations that finished)."""
    gain_names: tuple
    best_gains: np.ndarray        # (K, D)
    best_objective: np.ndarray    # (K,)
    best_iteration: np.ndarray    # (K,) first iteration at which the final best was found
    history_best: np.ndarray      # (T, K) best-so-far J
    history_food: np.ndarray      # (T, K, D) food source
    history_median: np.ndarray    # (T, K) median J of the swarm
    compile_seconds: float
    run_seconds: float
    optimizer: str
    seeds: tuple
    history_failed: np.ndarray    # (T, K) candidates per iteration that scored +inf (diverged/NaN)
    interrupted: bool = False     # `stop` was set: the search ended early
    refinement: RefineResult | None = None   # search.refine_steps > 0: Adam from the best run's gains
    max_torque: np.ndarray | None = None     # (K, 6) N m: each run's objective.max_torque (None: none)


def strategy_params(cfg: Config, name: str):
    """The optimiser's hyperparameter pytree from cfg.search; ValueError for an unknown name."""
    s = cfg.search
    if name in ("alssa", "alssa_corrected"):
        return opt.ALSSAParams(s.population, s.iterations, s.w_max, s.w_min, s.b0, s.k0)
    if name in OPTIMIZER_NAMES:
        return opt.SwarmParams(s.population, s.iterations)
    raise ValueError(f"unknown optimizer {name!r}; allowed: {', '.join(OPTIMIZER_NAMES)}")


def _clock(seconds: float) -> str:
    """m:ss below an hour, h:mm:ss above (never wraps)."""
    if not np.isfinite(seconds):
        return "--:--"
    total = int(round(seconds))
    h, rest = divmod(total, 3600)
    m, sec = divmod(rest, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m:02d}:{sec:02d}"


class Progress:
    """A one-line progress bar fed from inside the compiled loop (host side).

    The batched search calls it once per run for each reported iteration; it shows the lowest
    best J among them.
    """

    def __init__(self, total: int, label: str = "", stream=None, enabled: bool = True):
        self.total, self.label, self.stream, self.enabled = total, label, stream, enabled
        self.start: float | None = None
        self.last = 0
        self.best = float("inf")

    def __call__(self, iteration, best) -> None:
        if not self.enabled:
            return
        it = int(iteration) + 1
        if it < self.last:       # unordered callbacks (several devices) may arrive late
            return
        if it == self.last:      # another run of the same iteration
            if not float(best) < self.best:
                return
            self.best = float(best)
        else:
            self.last, self.best = it, float(best)
        now = time.perf_counter()
        if self.start is None:
            self.start = now
        rate = (it - 1) / (now - self.start) if now > self.start and it > 1 else 0.0
        eta = (self.total - it) / rate if rate > 0 else float("nan")
        width = 24
        filled = int(width * it / self.total)
        bar = "#" * filled + "-" * (width - filled)
        stream = self.stream or sys.stderr
        stream.write(f"\r{self.label}[{bar}] {it}/{self.total}  best J {self.best:.4e}  "
                     f"{rate:6.1f} it/s  ETA {_clock(eta)} ")
        if it >= self.total:
            stream.write("\n")
        stream.flush()


def _traced_once(evaluate: Callable) -> Callable:
    """evaluate, traced to a jaxpr once per input shape and dtype and replayed after that.

    The search traces it twice or more with the same input (the base trace of the custom_vmap
    below, then its rule, once per pass of the while loop's batching fixpoint) under trace
    contexts that differ (the abstract mesh), so jit's own trace cache misses; each miss traced
    the rollout again (0.3-1 s). evaluate must close over no tracer (the engine's constants)."""
    from jax.extend.core import jaxpr_as_fun       # 27 ms to import: only where a search is built

    traced: dict[tuple, tuple] = {}

    def replay(x):
        key = (x.shape, jnp.dtype(x.dtype))
        if key not in traced:
            closed, out_shape = jax.make_jaxpr(evaluate, return_shape=True)(x)
            traced[key] = jaxpr_as_fun(closed), jax.tree_util.tree_structure(out_shape)
        fn, tree = traced[key]
        return jax.tree_util.tree_unflatten(tree, fn(x))

    return replay


def _one_batch_under_vmap(evaluate: Callable) -> Callable:
    """evaluate (B, D) -> pytree with leading axis B, which under vmap over runs evaluates the
    K x B candidates as ONE (K*B, D) batch (one kernel launch, one sharded batch) instead of a
    batched evaluation."""
    fn = jax.custom_batching.custom_vmap(_traced_once(evaluate))

    @fn.def_vmap
    def _rule(axis_size, in_batched, x):
        (batched,) = in_batched
        if not batched:
            out = fn(x)
            return out, jax.tree_util.tree_map(lambda _: False, out)
        k, b, d = x.shape
        out = jax.tree_util.tree_map(lambda y: y.reshape(k, b, *y.shape[1:]), fn(x.reshape(k * b, d)))
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return fn


def run_limits(cfg: Config, runs: int):
    """(K, 6) per-run objective.max_torque (K = runs x sweep values, limit-major) or None."""
    sweep = cfg.objective.max_torque_sweep
    if sweep:
        return np.repeat(np.asarray(sweep, dtype=float), runs)[:, None] * np.ones((1, 6))
    limit = max_torque_of(cfg)
    return None if limit is None else np.tile(np.asarray(limit, dtype=float), (runs, 1))


def make_search(engine: Engine, controller: str, optimizer: str,
                progress: Callable | None = None, progress_every: int = 10, stop=None):
    """A jitted `run(keys (K,), limits (K, 6) or None, lower (D,), upper (D,), params) ->
    (states, History)`, leaves with a leading K axis: `vmap` over the keys (and each run's
    torque limit) of `optimizer.minimize`.

    The K x N candidates of an iteration, each on the S scenarios of cfg.scenarios, are one batch
    of K x N x S metrics-only rollouts; each run's fitness is `objective.fitness_fn` with its own
    limit. With cfg.search.log_space the optimiser sees log-gains (lower/upper are then the log
    box) and the rollouts get exp of them. `stop` (an object with `is_set()`) ends every run
    after the iteration during which it was set.
    """
    strategy = opt.get_strategy(optimizer)
    fields = metric_fields(weights_of(engine.cfg))
    evaluate = _one_batch_under_vmap(jax.jit(scenario_metrics(engine, controller, fields=fields)))
    fit = fitness_fn(engine.cfg)
    log_space = engine.cfg.search.log_space

    def run(key, limit, lower, upper, params):
        def objective(flat):
            return fit(evaluate(jnp.exp(flat) if log_space else flat), limit)

        return opt.minimize(objective, strategy, key, lower, upper, params=params,
                            progress=progress, progress_every=progress_every, stop=stop)

    # the inner jit (as optimizer.make_minimize has it) keeps the closed-over constants inside
    # its call: without it the AOT-compiled search lost them ("compiled for 10 inputs but called
    # with 4") for evosax strategies
    return jax.jit(jax.vmap(jax.jit(run), in_axes=(0, 0, None, None, None)))


class _Relay:
    """A stable host callback and stop flag (so the compiled loop is reused) that forward to the
    current run's progress bar and `threading.Event`."""

    def __init__(self):
        self.target: Callable | None = None
        self.stop: threading.Event | None = None

    def __call__(self, iteration, best) -> None:
        if self.target is not None:
            self.target(iteration, best)

    def is_set(self) -> bool:
        return self.stop is not None and self.stop.is_set()


def _search_key(engine: Engine, controller: str, optimizer: str, runs: int) -> tuple:
    mesh = current_mesh()
    devices = None if mesh is None else tuple(d.id for d in mesh.devices.flat)
    return ("search", controller, optimizer, runs, engine.cfg.search.population,
            engine.cfg.search.iterations, devices)   # the config (sweep, scenarios) is the engine's


def compiled_search(engine: Engine, controller: str, optimizer: str, runs: int):
    """The compiled search for these shapes, built once per engine on its device (`placement`):
    (executable, relay, seconds)."""
    key = _search_key(engine, controller, optimizer, runs)
    if key not in engine.cache:
        with engine.placement():
            engine.cache[key] = _compile_search(engine, controller, optimizer, runs)
    return engine.cache[key]


def _compile_search(engine: Engine, controller: str, optimizer: str, runs: int):
    """compiled_search's build: (executable, relay, seconds)."""
    cfg = engine.cfg
    # A second engine's evosax search on the algorithm object cached by the first failed
    # ("compiled for 9 inputs but called with 4"): a fresh object for each compiled search.
    # Only where evosax is loaded already (get_strategy loads it for its strategies):
    # importing it costs 0.56 s that an ALSSA search does not need.
    evosax_adapter = sys.modules.get(f"{__package__}.evosax_strategies")
    if evosax_adapter is not None:
        evosax_adapter._algorithm.cache_clear()
    relay = _Relay()
    search = make_search(engine, controller, optimizer, relay, cfg.search.progress_every,
                         stop=relay)
    limits = run_limits(cfg, runs)
    total = runs if limits is None else limits.shape[0]
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(total))
    limits = None if limits is None else jnp.asarray(limits, engine.dtype)
    bound = jnp.zeros(len(engine.controllers[controller].gain_names), engine.dtype)
    t0 = time.perf_counter()
    executable = search.lower(keys, limits, bound, bound, strategy_params(cfg, optimizer)).compile(
        compiler_options=engine.compiler_options)
    return executable, relay, time.perf_counter() - t0


def _check_runs_and_seed(runs, seed) -> None:
    """run_search's runs in [1, MAX_RUNS] and seed in [0, MAX_SEED - runs + 1], both integers."""
    for what, value in (("runs", runs), ("seed", seed)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise TypeError(f"run_search: {what} must be an integer, got {value!r}")
    if not 1 <= runs <= MAX_RUNS:
        raise ValueError(f"run_search: runs must be in [1, {MAX_RUNS}], got {runs}")
    if not 0 <= seed <= MAX_SEED - runs + 1:
        raise ValueError(f"run_search: seed must be in [0, {MAX_SEED - runs + 1}] (seeds seed .. "
                         f"seed + runs - 1 must be <= {MAX_SEED}), got {seed}")


def run_search(engine: Engine, controller: str | None = None, optimizer: str | None = None, *,
               seed: int | None = None, runs: int | None = None, quiet: bool = False,
               label: str = "", lower=None, upper=None,
               stop: threading.Event | None = None) -> SearchResult:
    """Run cfg.search (or the given overrides) and return numpy results.

    lower/upper: (D,) bounds for the controller (default cfg.search's; see `search_bounds`).
    With cfg.search.refine_steps > 0 the best run's gains are refined by gradient (see
    `alssa_jax.refine`); `refinement` holds J before and after and the seconds.
    stop: when set (e.g. by a signal handler) the search ends after the current iteration and the
    result has `interrupted=True` and the history of the iterations done. Not set, the result is
    bitwise the same as without it.
    The first call for a (controller, optimizer, runs) compiles; later calls with other seeds
    reuse the executable (compile_seconds is then 0).
    """
    if not isinstance(engine, Engine):
        raise TypeError(f"run_search: engine must be an Engine (alssa_jax.get_engine(config)), "
                        f"got {type(engine).__name__}")
    cfg = engine.cfg
    controller = controller or cfg.search.controller
    optimizer = optimizer or cfg.search.optimizer
    if not isinstance(controller, str) or controller not in engine.controllers:
        raise ValueError(f"run_search: unknown controller {controller!r}; allowed: "
                         f"{', '.join(engine.controllers)}")
    if not isinstance(optimizer, str) or optimizer not in OPTIMIZER_NAMES:
        raise ValueError(f"run_search: unknown optimizer {optimizer!r}; allowed: "
                         f"{', '.join(OPTIMIZER_NAMES)}")
    opt.get_strategy(optimizer)              # a missing optional library: a clear ValueError
    if cfg.search.population < MIN_POPULATION.get(optimizer, 1):
        raise ValueError(f"run_search: {optimizer} needs search.population >= "
                         f"{MIN_POPULATION[optimizer]}, got {cfg.search.population}")
    seed = cfg.search.seed if seed is None else seed
    runs = cfg.search.runs if runs is None else runs
    _check_runs_and_seed(runs, seed)
    engine.activate()
    log_space = cfg.search.log_space
    limits = run_limits(cfg, runs)
    fresh = _search_key(engine, controller, optimizer, runs) not in engine.cache
    seeds = tuple(seed + i for i in range(runs))
    if limits is not None:                    # a sweep: the same seeds for every limit
        seeds = seeds * (limits.shape[0] // runs)
    with engine.placement():                  # the engine's device (native: the host CPU)
        params = strategy_params(cfg, optimizer)
        lower, upper = search_bounds(engine, controller, lower, upper)
        if log_space:
            if not (np.all(np.asarray(lower) > 0)):
                raise ValueError(f"run_search: search.log_space needs lower > 0, got {np.asarray(lower).tolist()}")
            lower, upper = jnp.log(lower), jnp.log(upper)
        executable, relay, compile_s = compiled_search(engine, controller, optimizer, runs)
        keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds))
        relay.target = Progress(cfg.search.iterations, label, enabled=not quiet)
        relay.stop = stop
        t0 = time.perf_counter()
        try:
            states, hist = executable(keys, None if limits is None else jnp.asarray(limits, engine.dtype),
                                      lower, upper, params)
            jax.block_until_ready(hist)
        finally:
            relay.target, relay.stop = None, None
        run_s = time.perf_counter() - t0
    done = int(np.asarray(states.iteration)[0])
    interrupted = done < cfg.search.iterations
    if interrupted and not quiet:
        sys.stderr.write("\n")
    # (K, T, ...) -> (T, K, ...), truncated to the iterations done
    tk = lambda x: np.moveaxis(np.asarray(x), 0, 1)[:done]
    best_hist = tk(hist.best_fitness)
    to_gains = np.exp if log_space else np.asarray
    best_gains, best_j = to_gains(np.asarray(states.best_position)), np.asarray(states.best_fitness)
    refinement = None
    if cfg.search.refine_steps > 0 and not interrupted and np.isfinite(best_j).any():
        refinement = refine_gains(engine, controller, best_gains[int(np.argmin(best_j))],
                                  steps=cfg.search.refine_steps,
                                  learning_rate=cfg.search.refine_learning_rate,
                                  lower=to_gains(np.asarray(lower)), upper=to_gains(np.asarray(upper)))
    return SearchResult(engine.controllers[controller].gain_names, best_gains, best_j,
                        iterations_to_within(best_hist, 0.0),
                        best_hist, to_gains(tk(hist.best_position)), tk(hist.median_fitness),
                        compile_s if fresh else 0.0, run_s, optimizer, seeds,
                        tk(hist.num_failed), interrupted, refinement, limits)


__all__ = ["Progress", "SearchResult", "compiled_search", "iterations_to_within", "make_search",
           "run_limits", "run_search", "search_bounds", "search_objective", "strategy_params"]
