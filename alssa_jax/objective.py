"""The tuning objective: what the search and the gradient refinement minimise.

- `cost`: w_J J + w_tv sum_j TV_j + w_peak max_j |tau|_j + w_mean mean_j ss-mean_j
  + w_max max_j ss-max_j of a rollout's `Metrics`. The default weights (1, 0, 0, 0, 0) give the
  paper's eq. 34 exactly.
- Feasibility first: a candidate whose commanded peak |tau_j| exceeds `max_torque_j` on any joint
  (in any scenario) gets `INFEASIBLE * (1 + v)`, v its largest relative excess, so every
  infeasible candidate ranks behind every feasible one and among themselves by how far they are
  out; a diverged (non-finite) one stays +inf, behind both.
- `aggregate` over the scenario axis: "mean", "worst" (max) or "cvar" (mean of the worst
  ceil((1 - level) S) values; level 0 is the mean, level -> 1 the worst case).
- `scenario_metrics(engine, controller)`: flat gains (B, D) -> Metrics (B, S) on the config's
  scenario batch (cfg.scenarios' draw; S = 1 nominal by default), one batch of B x S rollouts;
  `fitness_fn(cfg)` reduces it by cfg.objective; `search_objective` is the two composed, a pure
  JAX function for compiled code; `search_bounds`: the box it is searched in.

The cost functions are pure array code (numpy or jax.numpy, chosen by the input) on any object
with the Metrics fields.
"""

from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .rollout import Engine
from .sharding import constrain_batch

INFEASIBLE = 1e20            # every feasible cost is far below this (J <= 1e3 rad by the freeze)
AGGREGATES = ("mean", "worst", "cvar")


def _xp(x: Any):
    return np if isinstance(x, (np.ndarray, np.generic, float, int)) else jnp


class ObjectiveWeights(NamedTuple):
    """Weights of the cost terms (units: 1/rad for errors, 1/(N m) for torques)."""
    tracking: float = 1.0          # J, eq. 34
    torque_variation: float = 0.0  # sum over joints of sum_k |tau_k - tau_{k-1}|
    peak_torque: float = 0.0       # max over joints of max_k |tau|
    steady_mean: float = 0.0       # mean over joints of the steady-window mean |e|
    steady_max: float = 0.0        # max over joints of the steady-window max |e|


def cost(metrics, weights: ObjectiveWeights = ObjectiveWeights()):
    """The weighted cost, shape metrics.objective.shape. Terms with weight 0 are left out."""
    xp = _xp(metrics.objective)
    total = weights.tracking * metrics.objective
    if weights.torque_variation:
        total = total + weights.torque_variation * xp.sum(metrics.torque_variation, axis=-1)
    if weights.peak_torque:
        total = total + weights.peak_torque * xp.max(metrics.peak_torque, axis=-1)
    if weights.steady_mean:
        total = total + weights.steady_mean * xp.mean(metrics.steady_mean_error, axis=-1)
    if weights.steady_max:
        total = total + weights.steady_max * xp.max(metrics.steady_max_error, axis=-1)
    return total


def excess(metrics, max_torque):
    """max_j (peak |tau_j| - max_torque_j) / max_torque_j, signed (< 0 inside the limit); shape
    metrics.objective.shape. max_torque: N m, scalar or (6,); None: no limit (-inf everywhere)."""
    xp = _xp(metrics.objective)
    if max_torque is None:
        return xp.full_like(metrics.objective, -xp.inf)
    limit = xp.asarray(max_torque, dtype=metrics.peak_torque.dtype)
    return xp.max((metrics.peak_torque - limit) / limit, axis=-1)


def violation(metrics, max_torque):
    """Largest relative excess of the commanded peak |tau| over `max_torque` (N m, scalar or (6,)).

    0 when within the limit; shape metrics.objective.shape. None: no limit (0 everywhere).
    """
    xp = _xp(metrics.objective)
    if max_torque is None:
        return xp.zeros_like(metrics.objective)
    return xp.maximum(excess(metrics, max_torque), 0.0)


HINGE_WIDTH = 1e-3    # relative torque excess over which the gradient pass's hinge turns on


def smooth_hinge(x, width: float = HINGE_WIDTH):
    """width * softplus(x / width): a differentiable max(x, 0) (>= it, within width ln 2)."""
    return width * jnp.logaddexp(0.0, x / width)


def penalise(value, excess):
    """Feasibility-first fitness from a cost and its violation; NaN becomes +inf."""
    xp = _xp(value)
    out = xp.where(excess > 0, INFEASIBLE * (1.0 + excess), value)
    return xp.where(xp.isnan(out), xp.inf, out)


def is_feasible(fitness_values, num_scenarios: int):
    """Whether aggregated fitness values come from candidates feasible in every scenario: any
    infeasible scenario lifts the mean, CVaR or worst of S values to >= INFEASIBLE / S."""
    xp = _xp(fitness_values)
    return xp.asarray(fitness_values) < INFEASIBLE / max(1, num_scenarios)


def aggregate(values, rule: str = "mean", level: float = 0.9):
    """Reduce the last (scenario) axis of `values` (..., S) by `rule`; +inf anywhere stays +inf."""
    xp = _xp(values)
    if rule == "mean":
        return xp.mean(values, axis=-1)
    if rule == "worst":
        return xp.max(values, axis=-1)
    if rule == "cvar":
        if not 0.0 <= level < 1.0:
            raise ValueError(f"cvar level: must be in [0, 1), got {level!r}")
        count = cvar_count(values.shape[-1], level)
        worst = xp.sort(values, axis=-1)[..., values.shape[-1] - count:]
        return xp.mean(worst, axis=-1)
    raise ValueError(f"aggregate rule: allowed {', '.join(AGGREGATES)}; got {rule!r}")


def cvar_count(num_scenarios: int, level: float) -> int:
    """How many of S scenarios the CVaR at `level` averages: ceil((1 - level) S), at least 1."""
    return max(1, min(num_scenarios, math.ceil((1.0 - level) * num_scenarios - 1e-9)))


def fitness(metrics, *, weights: ObjectiveWeights = ObjectiveWeights(), max_torque=None,
            rule: str = "mean", level: float = 0.9):
    """One fitness per candidate from metrics of shape (N, S[, 6]): penalise, then aggregate."""
    per_scenario = penalise(cost(metrics, weights), violation(metrics, max_torque))
    return aggregate(per_scenario, rule, level)


def weights_of(cfg) -> ObjectiveWeights:
    """cfg.objective's weights."""
    o = cfg.objective
    return ObjectiveWeights(o.tracking, o.torque_variation, o.peak_torque, o.steady_mean, o.steady_max)


def max_torque_of(cfg):
    """cfg.objective.max_torque as a (6,) tuple, or None for no limit."""
    return tuple(cfg.objective.max_torque) or None


def scenario_batch(engine: Engine, table=None):
    """The batched Scenario (S,) the search scores: `table` (a draw or grid), else cfg.scenarios'
    tuning draw, else the config's nominal scenario with S = 1."""
    from .scenarios import to_scenario, tuning_table
    table = tuning_table(engine.cfg) if table is None else table
    with engine.precision():
        batch = (jax.tree_util.tree_map(lambda x: x[None], engine.scenario()) if table is None
                 else to_scenario(table, engine.cfg, engine.dtype))
    # numpy leaves: closed over by the compiled search they are literals of its program, not
    # hoisted constant arguments (which a second engine's compiled search lost: native executor)
    return jax.tree_util.tree_map(np.asarray, batch)


def metric_fields(weights: ObjectiveWeights) -> tuple[str, ...]:
    """The Metrics fields `fitness` reads under these weights: J, the divergence flag, the peak
    torque (the feasibility check, whatever limit a run is given) and each weighted term's."""
    fields = ["objective", "diverged", "peak_torque"]
    for weight, field in ((weights.torque_variation, "torque_variation"),
                          (weights.steady_mean, "steady_mean_error"),
                          (weights.steady_max, "steady_max_error")):
        if weight:
            fields.append(field)
    return tuple(fields)


def scenario_metrics(engine: Engine, controller: str, scenarios=None, *, metrics=None,
                     fields: tuple[str, ...] | None = None) -> Callable:
    """flat gains (B, D) -> Metrics with leading axes (B, S): every candidate on every scenario
    of the batched `scenarios` (default `scenario_batch(engine)`), evaluated as ONE batch of
    B x S rollouts (candidate-major). Pure JAX, for compiled code. metrics: the batched rollout
    (gains (B S,), scenarios (B S,)) -> Metrics (default the engine's executor)."""
    ctrl = engine.controllers[controller]
    scenarios = scenario_batch(engine) if scenarios is None else scenarios
    s = jax.tree_util.tree_leaves(scenarios)[0].shape[0]
    if metrics is None and s == 1 and engine.takes_fixed_scenario:
        # one scenario for every candidate (a nominal search): the kernel builds it in
        one = jax.tree_util.tree_map(lambda x: np.asarray(x)[0], scenarios)
        fixed = engine.metrics_fn(controller, fixed_scenario=one, fields=fields)

        def evaluate_fixed(flat_gains):
            b = flat_gains.shape[0]
            out = fixed(ctrl.gains(constrain_batch(flat_gains)), None)
            return jax.tree_util.tree_map(lambda x: x.reshape(b, 1, *x.shape[1:]), out)

        return evaluate_fixed
    metrics = engine.metrics_fn(controller, fields=fields) if metrics is None else metrics

    def evaluate(flat_gains):
        b, d = flat_gains.shape
        flat = jnp.repeat(constrain_batch(flat_gains), s, axis=0)          # (B S, D)
        scen = jax.tree_util.tree_map(
            lambda x: constrain_batch(jnp.broadcast_to(x[None], (b, *x.shape)).reshape(b * s, *x.shape[1:])),
            scenarios)
        out = metrics(ctrl.gains(flat), scen)
        return jax.tree_util.tree_map(lambda x: x.reshape(b, s, *x.shape[1:]), out)

    return evaluate


def fitness_fn(cfg) -> Callable:
    """(Metrics (B, S[, 6]), max_torque (6,) or None) -> (B,) fitness by cfg.objective."""
    weights = weights_of(cfg)
    rule, level = cfg.objective.aggregate, cfg.objective.cvar_level

    def fit(m, max_torque):
        return fitness(m, weights=weights, max_torque=max_torque, rule=rule, level=level)

    return fit


def smooth_fitness_fn(cfg, penalty: float) -> Callable:
    """The gradient pass's fitness (refine.py): (Metrics (B, S[, 6]), max_torque or None) -> (B,)
    with the feasibility step `penalise` replaced by cost + penalty * smooth_hinge(excess), so
    that the peak-torque limit has a gradient on both sides; aggregated as cfg.objective says.
    No limit: the same values as `fitness_fn`."""
    weights = weights_of(cfg)
    rule, level = cfg.objective.aggregate, cfg.objective.cvar_level

    def fit(m, max_torque):
        value = cost(m, weights)
        if max_torque is not None:
            value = value + penalty * smooth_hinge(excess(m, max_torque))
        return aggregate(jnp.where(jnp.isnan(value), jnp.inf, value), rule, level)

    return fit


def search_objective(engine: Engine, controller: str, *, max_torque=None) -> Callable:
    """The search's fitness: flat gains (B, D) -> (B,) (+inf where diverged), by cfg.objective
    over cfg.scenarios' batch (the paper's J on the nominal scenario by default); a pure JAX
    function for use inside compiled code. max_torque: override cfg.objective.max_torque."""
    evaluate = scenario_metrics(engine, controller, fields=metric_fields(weights_of(engine.cfg)))
    fit = fitness_fn(engine.cfg)
    limit = max_torque_of(engine.cfg) if max_torque is None else max_torque

    def objective(flat_gains):
        return fit(evaluate(flat_gains), limit)

    return objective


def search_bounds(engine: Engine, controller: str, lower=None, upper=None):
    """(lower (D,), upper (D,)) for controller: the given ones, else cfg.search's when they have
    the controller's gain count. ValueError names a mismatch."""
    cfg = engine.cfg
    names = engine.controllers[controller].gain_names
    if lower is None and upper is None and len(cfg.search.lower) != len(names):
        raise ValueError(
            f"run_search: controller {controller!r} has {len(names)} gains ({', '.join(names)}) but "
            f"search.lower/upper have {len(cfg.search.lower)} (for {cfg.search.controller!r}); "
            f"pass lower= and upper= with {len(names)} values, or set search.controller")
    lower = cfg.search.lower if lower is None else lower
    upper = cfg.search.upper if upper is None else upper
    lo, hi = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    for what, b in (("lower", lo), ("upper", hi)):
        if b.shape != (len(names),):
            raise ValueError(f"run_search: {what} must have shape ({len(names)},) for {controller!r} "
                             f"({', '.join(names)}), got {b.shape}")
    if not np.all(lo < hi):
        raise ValueError(f"run_search: need lower < upper element-wise, got {lo.tolist()} and {hi.tolist()}")
    return jnp.asarray(lo, engine.dtype), jnp.asarray(hi, engine.dtype)

