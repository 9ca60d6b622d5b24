"""Scenario draws for robust tuning and the held-out grid they are judged on.

A scenario range maps a field of `Scenario` to (low, high); fields not listed keep the config's
nominal value. `draw` samples S scenarios uniformly with a seed (the tuning draw); `grid` is the
held-out set: every combination of {low, mid, high} of the varying fields (or {low, high} plus the
centre when that would exceed `max_points`). A continuous uniform draw almost surely misses every
grid point, and the grid holds the range's corners, which no draw reaches: the two are disjoint.
"""

from __future__ import annotations

import itertools
from typing import Mapping

import numpy as np

# The fields a scenario can vary, with their units (joint-wide scalars: the same on every joint).
FIELDS = {
    "model_scale": "1 (nominal model = scale x true model)",
    "disturbance_amplitude": "N m",
    "disturbance_frequency": "rad/s",
    "viscous_friction": "N m s/rad",
    "coulomb_friction": "N m",
    "payload_mass": "kg (point mass on the flange)",
    "initial_position": "rad (every joint)",
    "initial_velocity": "rad/s (every joint)",
}


def check_ranges(ranges: Mapping[str, tuple[float, float]]) -> None:
    """ValueError naming the first bad entry (unknown field, low > high, non-finite)."""
    for name, rng in ranges.items():
        if name not in FIELDS:
            raise ValueError(f"scenarios.{name}: unknown field; allowed: {', '.join(FIELDS)}")
        if len(rng) != 2 or not all(np.isfinite(rng)) or rng[0] > rng[1]:
            raise ValueError(f"scenarios.{name}: expected [low, high] with low <= high, got {list(rng)}")


def draw(ranges: Mapping[str, tuple[float, float]], count: int, seed: int) -> dict[str, np.ndarray]:
    """`count` scenarios, each field (count,) float64, uniform in its range (numpy, seeded)."""
    check_ranges(ranges)
    rng = np.random.default_rng(seed)
    return {name: rng.uniform(lo, hi, size=count) if hi > lo else np.full(count, float(lo))
            for name, (lo, hi) in ranges.items()}


def grid_size(ranges: Mapping[str, tuple[float, float]], max_points: int = 729) -> int:
    """How many points `grid` makes: 3^n for n varying fields if that fits max_points, else
    2^n corners + the centre (which may exceed max_points: `grid` then refuses)."""
    n = sum(1 for lo, hi in ranges.values() if hi > lo)
    return 3 ** n if _three_levels(n, max_points) else 2 ** n + 1


def _three_levels(varying: int, max_points: int) -> bool:
    """Whether the grid of `varying` fields takes each at three levels (3^n points fit), else
    at its two ends plus the centre point."""
    return 3 ** varying <= max_points


def grid(ranges: Mapping[str, tuple[float, float]], max_points: int = 729) -> dict[str, np.ndarray]:
    """The held-out grid: each field (G,) float64 (see the module docstring)."""
    check_ranges(ranges)
    varying = [n for n, (lo, hi) in ranges.items() if hi > lo]
    fixed = {n: float(lo) for n, (lo, hi) in ranges.items() if not hi > lo}
    if _three_levels(len(varying), max_points):
        levels = {n: (ranges[n][0], 0.5 * (ranges[n][0] + ranges[n][1]), ranges[n][1]) for n in varying}
        points = list(itertools.product(*(levels[n] for n in varying)))
    else:
        points = list(itertools.product(*((ranges[n][0], ranges[n][1]) for n in varying)))
        points.append(tuple(0.5 * (ranges[n][0] + ranges[n][1]) for n in varying))
        if len(points) > max_points:
            raise ValueError(f"scenarios: {len(varying)} varying fields make a held-out grid of "
                             f"{len(points)} points, more than {max_points}")
    out = {n: np.array([p[i] for p in points], dtype=np.float64) for i, n in enumerate(varying)}
    out.update({n: np.full(len(points), v) for n, v in fixed.items()})
    return out


def count(table: Mapping[str, np.ndarray]) -> int:
    """Number of scenarios in a draw or grid."""
    return len(next(iter(table.values()))) if table else 0


def nominal_value(name: str, cfg) -> float:
    """The config's nominal value of a scenario field (plant or task section)."""
    if name in ("initial_position", "initial_velocity"):
        return float(getattr(cfg.task, name))
    if name == "payload_mass":
        return 0.0
    return float(getattr(cfg.plant, name))


def applied_fields(table: Mapping[str, np.ndarray]) -> tuple[str, ...]:
    """The fields of `table` that `types.Scenario` carries (the rest cannot reach a rollout)."""
    from .types import Scenario
    return tuple(n for n in table if n in Scenario._fields)


def to_scenario(table: Mapping[str, np.ndarray], cfg, dtype=None):
    """A batched `types.Scenario` (S,) from a draw or grid: each Scenario field from `table` when
    given, else nominal. Only the fields Scenario has are passed (fields added to Scenario later,
    e.g. friction or payload, are picked up here unchanged); a Scenario field whose value is None
    by default (nominal) stays None unless the table gives it. initial_position / velocity are
    broadcast to (S, 6)."""
    import jax.numpy as jnp

    from .types import NUM_JOINTS, Scenario
    s = count(table)
    if s == 0:
        raise ValueError("to_scenario: the scenario table is empty")
    dtype = jnp.zeros(()).dtype if dtype is None else dtype
    defaults = getattr(Scenario, "_field_defaults", {})
    values = {}
    for name in Scenario._fields:
        if name in table:
            v = jnp.asarray(np.asarray(table[name], dtype=np.float64), dtype)
        elif name in defaults:            # optional field: None = nominal
            values[name] = defaults[name]
            continue
        else:
            v = jnp.full((s,), nominal_value(name, cfg), dtype)
        if name in ("initial_position", "initial_velocity"):
            v = jnp.broadcast_to(v[:, None], (s, NUM_JOINTS))
        values[name] = v
    return Scenario(**values)


def tuning_table(cfg) -> dict[str, np.ndarray] | None:
    """The search's draw of cfg.scenarios (None when count = 0: the nominal scenario only)."""
    sc = cfg.scenarios
    if sc.count == 0:
        return None
    table = draw(sc.ranges(), sc.count, sc.seed)
    return table or {"model_scale": np.full(sc.count, float(cfg.plant.model_scale))}


def heldout_table(cfg) -> dict[str, np.ndarray]:
    """The held-out grid of cfg.scenarios' ranges (disjoint from the tuning draw)."""
    return grid(cfg.scenarios.ranges(), cfg.scenarios.heldout_points)


def evaluate_gain_sets(engine, controller: str, gain_sets: Mapping[str, np.ndarray],
                       table: Mapping[str, np.ndarray], *, max_torque=None) -> dict:
    """Each gain set (D,) on every scenario of `table` (one batch of len(gain_sets) x S
    rollouts, the same engine: plant, saturation, horizon and precision alike for every set):
    {name: {"J", "peak_torque" (commanded, max over joints), "torque_variation" (sum over
    joints): lists of S floats, "infeasible": how many scenarios exceed max_torque (N m, scalar
    or (6,); None: 0), "saturated": how many command more than the drive's
    plant.torque_limit on some joint (the drive clipped it; 0 without a limit)}}."""
    import jax

    names = list(gain_sets)
    s = count(table)
    gains = np.repeat(np.stack([np.asarray(gain_sets[n], dtype=float) for n in names]), s, axis=0)
    with engine.precision():
        one = to_scenario(table, engine.cfg, engine.dtype)
        scen = jax.tree_util.tree_map(lambda x: np.concatenate([np.asarray(x)] * len(names)), one)
        m = engine.evaluate(controller, gains, scen)
    j = np.asarray(m.objective, dtype=float).reshape(len(names), s)
    peak = np.asarray(m.peak_torque, dtype=float).reshape(len(names), s, -1)
    tv = np.asarray(m.torque_variation, dtype=float).reshape(len(names), s, -1)

    def over(i, limit):
        if limit is None or not len(np.atleast_1d(limit)):
            return 0
        return int(np.any(peak[i] > np.asarray(limit, dtype=float), axis=-1).sum())

    drive = tuple(engine.cfg.plant.torque_limit) or None
    return {n: {"J": j[i].tolist(), "peak_torque": peak[i].max(axis=-1).tolist(),
                "torque_variation": tv[i].sum(axis=-1).tolist(),
                "infeasible": over(i, max_torque), "saturated": over(i, drive)}
            for i, n in enumerate(names)}


def nominal_table(cfg) -> dict[str, np.ndarray]:
    """The config's nominal scenario as a one-point table (every Scenario field nominal)."""
    return {"model_scale": np.array([float(cfg.plant.model_scale)])}


def table_points(table: Mapping[str, np.ndarray]) -> list[dict]:
    """A draw or grid as a list of {field: value} (for result.json)."""
    return [{k: float(v[i]) for k, v in table.items()} for i in range(count(table))]
