"""The tuning objective's terms, feasibility-first ranking and scenario aggregation on hand-made
fitness tables; scenario draws and the held-out grid."""

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
import pytest

from alssa_jax import objective as ob
from alssa_jax import scenarios as sc


class M(NamedTuple):
    objective: object
    steady_mean_error: object
    steady_max_error: object
    torque_variation: object
    peak_torque: object


def _metrics(J, peak, tv=None):
    J = np.asarray(J, float)
    peak = np.broadcast_to(np.asarray(peak, float)[..., None], J.shape + (6,)).copy()
    tv = np.zeros(J.shape + (6,)) if tv is None else np.broadcast_to(np.asarray(tv, float)[..., None], J.shape + (6,))
    err = np.where(np.isfinite(J), 0.5, np.inf)[..., None] * np.ones(6)
    return M(J, 0.5 * err, err, tv, peak)


def test_default_cost_is_the_papers_J():
    m = _metrics([0.3, 0.1, 0.2], [5.0, 50.0, 9.0])
    np.testing.assert_array_equal(ob.cost(m), m.objective)
    one_scenario = M(*(x[:, None] for x in m))                   # (N, S=1)
    np.testing.assert_array_equal(ob.fitness(one_scenario), m.objective)


def test_weighted_terms():
    m = _metrics([0.1], [4.0], tv=[2.0])
    w = ob.ObjectiveWeights(tracking=2.0, torque_variation=0.5, peak_torque=0.25, steady_mean=1.0, steady_max=3.0)
    expected = 2 * 0.1 + 0.5 * 12.0 + 0.25 * 4.0 + 1.0 * 0.25 + 3.0 * 0.5
    np.testing.assert_allclose(ob.cost(m, w), [expected])


def test_infeasible_ranks_behind_every_feasible_and_by_excess():
    # candidate 0: great J but over the limit; 1: within; 2: far over; 3: diverged
    m = _metrics([0.001, 0.5, 0.0001, np.inf], [12.0, 9.0, 30.0, np.inf])
    f = ob.penalise(ob.cost(m), ob.violation(m, 10.0))
    order = np.argsort(f)
    assert list(order) == [1, 0, 2, 3]
    assert f[1] == 0.5 and np.isinf(f[3]) and 1e20 < f[0] < f[2] < np.inf
    # per-joint limits
    v = ob.violation(_metrics([0.1], [9.0]), [10, 10, 10, 10, 10, 8.0])
    np.testing.assert_allclose(v, [1.0 / 8.0])
    assert np.all(ob.violation(m, None) == 0)


def test_nan_cost_becomes_inf():
    f = ob.penalise(np.array([np.nan, 1.0]), np.zeros(2))
    assert np.isinf(f[0]) and f[1] == 1.0


TABLE = np.array([[1.0, 2.0, 3.0, 10.0],      # 3 candidates x 4 scenarios
                  [4.0, 4.0, 4.0, 4.0],
                  [0.5, np.inf, 0.5, 0.5]])


@pytest.mark.parametrize("xp", [np, jnp])
def test_aggregation_rules_on_a_hand_made_table(xp):
    t = xp.asarray(TABLE)
    np.testing.assert_allclose(ob.aggregate(t, "mean"), [4.0, 4.0, np.inf])
    np.testing.assert_allclose(ob.aggregate(t, "worst"), [10.0, 4.0, np.inf])
    np.testing.assert_allclose(ob.aggregate(t, "cvar", 0.5), [6.5, 4.0, np.inf])    # worst 2 of 4
    np.testing.assert_allclose(ob.aggregate(t, "cvar", 0.75), [10.0, 4.0, np.inf])  # worst 1
    np.testing.assert_allclose(ob.aggregate(t, "cvar", 0.0), [4.0, 4.0, np.inf])    # = mean
    # ranking: mean ties 0 and 1; worst case prefers the steady candidate 1
    assert int(np.argmin(np.asarray(ob.aggregate(t, "worst")))) == 1


def test_cvar_count_and_bad_rules():
    assert [ob.cvar_count(32, a) for a in (0.0, 0.5, 0.9, 0.99)] == [32, 16, 4, 1]
    with pytest.raises(ValueError, match="allowed mean, worst, cvar"):
        ob.aggregate(TABLE, "median")
    with pytest.raises(ValueError, match="cvar level"):
        ob.aggregate(TABLE, "cvar", 1.0)


RANGES = {"model_scale": (0.6, 1.0), "disturbance_amplitude": (0.0, 1.0),
          "payload_mass": (0.0, 2.0), "initial_position": (0.05, 0.05)}


def test_draw_is_seeded_and_in_range():
    a, b, c = sc.draw(RANGES, 64, 1), sc.draw(RANGES, 64, 1), sc.draw(RANGES, 64, 2)
    for k in RANGES:
        np.testing.assert_array_equal(a[k], b[k])
        lo, hi = RANGES[k]
        assert a[k].shape == (64,) and np.all((a[k] >= lo) & (a[k] <= hi))
    assert not np.array_equal(a["model_scale"], c["model_scale"])
    assert np.all(a["initial_position"] == 0.05)


def test_heldout_grid_covers_the_corners_and_is_disjoint_from_the_draw():
    g = sc.grid(RANGES)
    assert sc.count(g) == 27                                  # 3 varying fields, 3 levels each
    pts = {tuple(g[k][i] for k in RANGES) for i in range(27)}
    assert (0.6, 0.0, 0.0, 0.05) in pts and (1.0, 1.0, 2.0, 0.05) in pts
    d = sc.draw(RANGES, 256, 0)
    drawn = {tuple(d[k][i] for k in RANGES) for i in range(256)}
    assert not (pts & drawn)
    big = {k: (0.0, 1.0) for k in sc.FIELDS}                  # 8 fields: 2^8 + centre
    assert sc.count(sc.grid(big)) == 257 == sc.grid_size(big)
    assert sc.grid_size(RANGES) == 27 and sc.grid_size(RANGES, 26) == 9   # 2^3 + centre
    one = {"model_scale": (0.5, 1.5)}                         # 3 levels = 2 corners + centre
    assert sc.grid_size(one, 2) == 3
    with pytest.raises(ValueError, match="more than 2"):      # over its cap: refused
        sc.grid(one, 2)


def test_bad_ranges_name_the_field():
    with pytest.raises(ValueError, match="scenarios.mass: unknown field"):
        sc.draw({"mass": (0, 1)}, 4, 0)
    with pytest.raises(ValueError, match="scenarios.model_scale: expected"):
        sc.draw({"model_scale": (1.0, 0.5)}, 4, 0)
