"""The gain search: T iterations of ask -> batched rollouts -> tell as one compiled `lax.scan`.

K independent runs (seeds) share each iteration's batch: the K x N candidates are evaluated as one
vmapped batch of metrics-only rollouts, the optimiser states are vmapped over K. Progress reaches
the host from inside the compiled loop through `jax.debug.callback`; the loop is never split.
"""

from __future__ import annotations

import sys
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import optimizer as opt
from .config import Config
from .rollout import Engine
from .sharding import constrain_batch, current_mesh


class SearchResult(NamedTuple):
    """numpy results of K runs. D = number of gains, T = iterations."""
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


def strategy_params(cfg: Config, name: str):
    """The optimiser's hyperparameter pytree from cfg.search."""
    s = cfg.search
    if name in ("alssa", "alssa_corrected"):
        return opt.ALSSAParams(s.population, s.iterations, s.w_max, s.w_min, s.b0, s.k0)
    if name == "ssa":
        return opt.SSAParams(s.population, s.iterations)
    return opt.RandomSearchParams(s.population, s.iterations)


class Progress:
    """A one-line progress bar fed from inside the compiled loop (host side)."""

    def __init__(self, total: int, label: str = "", stream=None, enabled: bool = True):
        self.total, self.label, self.stream, self.enabled = total, label, stream, enabled
        self.start: float | None = None
        self.last = 0

    def __call__(self, iteration, best) -> None:
        if not self.enabled:
            return
        it = int(iteration) + 1
        if it <= self.last:      # unordered callbacks (several devices) may repeat or arrive late
            return
        self.last = it
        now = time.perf_counter()
        if self.start is None:
            self.start = now
        rate = (it - 1) / (now - self.start) if now > self.start and it > 1 else 0.0
        eta = (self.total - it) / rate if rate > 0 else float("nan")
        width = 24
        filled = int(width * it / self.total)
        bar = "#" * filled + "-" * (width - filled)
        eta_s = time.strftime("%M:%S", time.gmtime(eta)) if np.isfinite(eta) else "--:--"
        stream = self.stream or sys.stderr
        stream.write(f"\r{self.label}[{bar}] {it}/{self.total}  best J {float(best):.4e}  "
                     f"{rate:6.1f} it/s  ETA {eta_s} ")
        if it >= self.total:
            stream.write("\n")
        stream.flush()


def make_search(engine: Engine, controller: str, optimizer: str,
                progress: Callable | None = None, progress_every: int = 10):
    """A jitted `run(keys (K,), lower (D,), upper (D,), params) -> (states, History (T, K ...))`.

    K is the number of keys. New seeds or bounds reuse the compiled loop; the population, the
    iterations and K fix shapes.
    """
    strategy = opt.get_strategy(optimizer)
    metrics = engine.metrics_fn(controller)
    ctrl = engine.controllers[controller]
    scenario = engine.scenario()

    def objective(flat_gains):                       # (B, D) -> (B,)
        flat_gains = constrain_batch(flat_gains)
        b = flat_gains.shape[0]
        scen = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (b, *x.shape)), scenario)
        scen = jax.tree_util.tree_map(constrain_batch, scen)
        return metrics(ctrl.gains(flat_gains), scen).objective

    # Ordered host callbacks are single-device only; sharded searches report unordered.
    ordered = current_mesh() is None

    def run(keys, lower, upper, params):
        num_iter = int(params.num_iterations)
        init = jax.vmap(lambda k: strategy.init(k, lower, upper, params))
        ask = jax.vmap(lambda s: strategy.ask(s, params))
        tell = jax.vmap(lambda s, c, f: strategy.tell(s, c, f, params))

        def body(states, _):
            cands, states = ask(states)                         # (K, N, D)
            k, n, d = cands.shape
            fitness = objective(cands.reshape(k * n, d)).reshape(k, n)
            t = states.iteration[0]
            states = tell(states, cands, fitness)
            if progress is not None:
                jax.lax.cond((t % progress_every == 0) | (t == num_iter - 1),
                             lambda: jax.debug.callback(progress, t, jnp.min(states.best_fitness),
                                                        ordered=ordered),
                             lambda: None)
            med = jax.vmap(opt._median)(states.fitness)
            return states, opt.History(states.best_fitness, states.best_position, med)

        return jax.lax.scan(body, init(keys), None, length=num_iter)

    return jax.jit(run)


class _Relay:
    """A stable host callback (so the compiled loop is reused) that forwards to the current bar."""

    def __init__(self):
        self.target: Callable | None = None

    def __call__(self, iteration, best) -> None:
        if self.target is not None:
            self.target(iteration, best)


def _search_key(engine: Engine, controller: str, optimizer: str, runs: int) -> tuple:
    mesh = current_mesh()
    devices = None if mesh is None else tuple(d.id for d in mesh.devices.flat)
    return ("search", controller, optimizer, runs, engine.cfg.search.population,
            engine.cfg.search.iterations, devices)


def compiled_search(engine: Engine, controller: str, optimizer: str, runs: int):
    """The compiled search for these shapes, built once per engine: (executable, relay)."""
    key = _search_key(engine, controller, optimizer, runs)
    if key not in engine.cache:
        cfg = engine.cfg
        relay = _Relay()
        search = make_search(engine, controller, optimizer, relay, cfg.search.progress_every)
        keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(runs))
        bound = jnp.zeros(len(engine.controllers[controller].gain_names), engine.dtype)
        t0 = time.perf_counter()
        executable = search.lower(keys, bound, bound, strategy_params(cfg, optimizer)).compile()
        engine.cache[key] = (executable, relay, time.perf_counter() - t0)
    return engine.cache[key]


def run_search(engine: Engine, controller: str | None = None, optimizer: str | None = None, *,
               seed: int | None = None, runs: int | None = None, quiet: bool = False,
               label: str = "") -> SearchResult:
    """Run cfg.search (or the given overrides) and return numpy results.

    The first call for a (controller, optimizer, runs) compiles; later calls with other seeds
    reuse the executable (compile_seconds is then 0).
    """
    cfg = engine.cfg
    controller = controller or cfg.search.controller
    optimizer = optimizer or cfg.search.optimizer
    seed = cfg.search.seed if seed is None else seed
    runs = cfg.search.runs if runs is None else runs
    engine.activate()
    fresh = _search_key(engine, controller, optimizer, runs) not in engine.cache
    executable, relay, compile_s = compiled_search(engine, controller, optimizer, runs)
    seeds = tuple(seed + i for i in range(runs))
    keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds))
    lower = jnp.asarray(cfg.search.lower, engine.dtype)
    upper = jnp.asarray(cfg.search.upper, engine.dtype)
    relay.target = Progress(cfg.search.iterations, label, enabled=not quiet)
    t0 = time.perf_counter()
    try:
        states, hist = executable(keys, lower, upper, strategy_params(cfg, optimizer))
        jax.block_until_ready(hist)
    finally:
        relay.target = None
    run_s = time.perf_counter() - t0
    best_hist = np.asarray(hist.best_fitness)                    # (T, K)
    return SearchResult(engine.controllers[controller].gain_names,
                        np.asarray(states.best_position), np.asarray(states.best_fitness),
                        iterations_to_within(best_hist, 0.0),
                        best_hist, np.asarray(hist.best_position), np.asarray(hist.median_fitness),
                        compile_s if fresh else 0.0, run_s, optimizer, seeds)


def iterations_to_within(history_best: np.ndarray, rel: float = 0.01) -> np.ndarray:
    """Per run, the first iteration whose best-so-far J is within rel of the run's final J."""
    final = history_best[-1]
    return np.array([int(np.argmax(history_best[:, k] <= final[k] * (1 + rel)))
                     for k in range(history_best.shape[1])])


__all__ = ["Progress", "SearchResult", "iterations_to_within", "make_search",
           "run_search", "strategy_params"]
