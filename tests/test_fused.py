"""sim.backend = "pallas": the one-kernel rollout equals the scan rollout and lowers to Triton.

Off a GPU the kernel runs in Pallas' interpreter, so these tests check its arithmetic; the
cross-platform lowering test checks that every primitive in it has a Triton lowering rule, which
is what a GPU build needs (the Triton compile itself happens on the GPU).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import assert_metrics_close, three_scenarios
from alssa_jax import joints
from alssa_jax.config import Config, ConfigError, SearchConfig, SimConfig
from alssa_jax.fused_rollout import BLOCK, LANE_BLOCK, lower_for_gpu
from alssa_jax.rollout import get_engine
from alssa_jax.search import run_search

CONTROLLERS = ["alssa_rbftsm", "rbf_fntsm", "gftsm"]


def _cfg(backend, precision="float64", integrator="euler", horizon=0.15, lanes=1):
    return Config(sim=SimConfig(horizon=horizon, backend=backend, precision=precision,
                                integrator=integrator, kernel_lanes=lanes))


def _gains(name, cfg, batch):
    d = len(get_engine(cfg).controllers[name].gain_names)
    g = np.random.default_rng(1).uniform(0.1, 3.0, (batch, d))
    g[2] = 1e5                      # diverges: must read +inf, and not disturb its neighbours
    return g


@pytest.mark.parametrize("lanes, batch", [(1, BLOCK + 5), (8, 2 * LANE_BLOCK - 1)])
@pytest.mark.parametrize("controller", CONTROLLERS)
def test_kernel_matches_scan_rollout(controller, lanes, batch):
    """Every metric, float64, a diverging rollout among them, a batch that is not a multiple of
    the block (padding); a rollout a thread (lanes 1) and a joint a thread (lanes 8).

    Euler only: XLA:CPU takes minutes to compile the interpreted rk4 kernel (4 forward passes
    a step), so rk4 is covered by the lowering tests below.
    """
    g = _gains(controller, _cfg("chain"), batch)
    ref = get_engine(_cfg("chain")).evaluate(controller, g)
    out = get_engine(_cfg("pallas", lanes=lanes)).evaluate(controller, g)
    assert np.asarray(ref.diverged)[2] and np.isinf(np.asarray(out.objective)[2])
    assert np.isfinite(np.asarray(out.objective)).sum() == batch - 1
    assert_metrics_close(ref, out, rtol=1e-11, atol=1e-15)


@pytest.mark.parametrize("precision,integrator", [("float64", "euler"), ("float32", "euler"),
                                                  ("float64", "rk4")])
@pytest.mark.parametrize("controller", CONTROLLERS)
def test_kernel_lowers_to_triton(controller, precision, integrator):
    engine = get_engine(_cfg("pallas", precision, integrator, horizon=0.01))
    text = lower_for_gpu(engine, controller, batch=30).as_text()
    assert "__gpu$xla.gpu.triton" in text
    assert text.count("__gpu$xla.gpu.triton") == 1          # the whole rollout: one launch


def test_search_with_pallas_backend_equals_chain():
    """The compiled search is backend-agnostic: same seed, same result as the scan rollout."""
    search = SearchConfig(population=5, iterations=3)
    results = []
    for backend in ("chain", "pallas"):
        engine = get_engine(dataclasses.replace(_cfg(backend, horizon=0.05), search=search))
        results.append(run_search(engine, optimizer="ssa", seed=3, quiet=True))
    np.testing.assert_allclose(results[1].best_gains, results[0].best_gains, rtol=1e-12)
    np.testing.assert_allclose(results[1].history_best, results[0].history_best, rtol=1e-12)


@pytest.mark.parametrize("lanes", [1, 8])
def test_kernel_float32_and_scenarios(lanes):
    """float32, per-rollout scenarios (initial state, disturbance, model error, friction,
    payload) in either kernel variant, against the scan rollout."""
    scan_cfg, lanes_cfg = _cfg("chain", "float32"), _cfg("pallas", "float32", lanes=lanes)
    g = np.tile([[2.0, 0.4, 0.5, 0.5, 0.5, 0.5]], (3, 1))
    scen = three_scenarios(get_engine(scan_cfg))
    scen = scen._replace(viscous_friction=jnp.asarray([0.1, 0.5, 0.0], jnp.float32),
                         payload_mass=jnp.asarray([0.0, 1.0, 2.5], jnp.float32))
    ref = get_engine(scan_cfg).evaluate("alssa_rbftsm", g, scen)
    out = get_engine(lanes_cfg).evaluate("alssa_rbftsm", g, scen)
    assert np.asarray(out.objective).dtype == np.float32
    assert len(set(np.asarray(out.objective).tolist())) == 3
    np.testing.assert_allclose(out.objective, ref.objective, rtol=2e-5)
    np.testing.assert_allclose(out.steady_max_error, ref.steady_max_error, rtol=2e-5)
    np.testing.assert_allclose(out.peak_torque, ref.peak_torque, rtol=2e-5)


def test_lane_reductions_ignore_padding():
    """joints' reductions on Lanes equal the array layout's (float64) with junk in the padding
    lanes; what they build has 0 there."""
    with jax.enable_x64(True):
        _lane_reductions_check()


def _lane_reductions_check():
    rng = np.random.default_rng(3)
    e, edot = rng.normal(size=(2, 5, 6))
    pad = lambda x, v: joints.Lanes(jnp.asarray(np.concatenate([x, np.full((5, 2), v)], -1)))
    le, ledot = pad(e, np.nan), pad(edot, 1e3)
    np.testing.assert_allclose(joints.joint_sum(le)[:, 0], joints.joint_sum(jnp.asarray(e)), rtol=1e-14)
    ok = joints.joint_all(pad(e < 1.0, False))[:, 0]
    np.testing.assert_array_equal(ok, np.all(e < 1.0, -1))
    centres, width = (-1.0, 0.0, 2.0), 0.7
    h = joints.rbf_features(joints.concat(le, ledot), centres, width)
    ref = joints.rbf_features(jnp.asarray(np.concatenate([e, edot], -1)), centres, width)
    np.testing.assert_allclose(np.concatenate(h, -1), ref, rtol=1e-13)
    mass = rng.normal(size=(5, 6, 6))
    rows = joints.PerJoint(joints.PerJoint(jnp.asarray(mass[:, i, j:j + 1]) for j in range(6))
                           for i in range(6))
    out = joints.matvec(rows, le).value
    np.testing.assert_allclose(out[:, :6], joints.matvec(jnp.asarray(mass), jnp.asarray(e)), rtol=1e-12)
    np.testing.assert_array_equal(out[:, 6:], 0.0)
    q_ref = joints.broadcast_joints(jnp.asarray(0.3), le).value
    np.testing.assert_array_equal(q_ref, np.where(np.arange(8) < 6, 0.3, 0.0) * np.ones((5, 1)))


@pytest.mark.parametrize("precision,integrator", [("float32", "euler"), ("float64", "rk4")])
def test_lanes_kernel_lowers_to_triton(precision, integrator):
    engine = get_engine(_cfg("pallas", precision, integrator, horizon=0.01, lanes=8))
    text = lower_for_gpu(engine, "alssa_rbftsm", batch=30).as_text()
    assert text.count("__gpu$xla.gpu.triton") == 1
    assert "fused_rollout_alssa_rbftsm_lanes8" in text


@pytest.mark.parametrize("lanes", [0, 2, 4, 16, 1.5, "8", True])
def test_kernel_lanes_bad_values(lanes):
    with pytest.raises(ConfigError, match="sim.kernel_lanes"):
        SimConfig(kernel_lanes=lanes)


def test_kernel_needs_a_per_joint_backend():
    """The kernel runs the shared step on per-joint vectors: MJX (array layout only) is refused."""
    engine = get_engine(Config(sim=SimConfig(horizon=0.01, backend="mjx", executor="kernel")))
    with pytest.raises(ConfigError, match="sim.executor = 'kernel' needs .* sim.backend is 'mjx'"):
        engine.metrics_fn("gftsm")


@pytest.mark.parametrize("lanes, batch", [(1, BLOCK + 3), (8, 2 * LANE_BLOCK - 1)])
def test_fixed_scenario_kernel_equals_the_passed_scenario(lanes, batch):
    """A scenario built into the kernel as constants (a nominal search's) gives the metrics of
    the same scenario passed to every rollout; each joint's initial state in its own place."""
    from alssa_jax.fused_rollout import make_metrics_fn
    from alssa_jax.types import Scenario

    engine = get_engine(_cfg("pallas", lanes=lanes, horizon=0.1))
    name = "alssa_rbftsm"
    one = Scenario(np.linspace(-0.05, 0.08, 6), np.linspace(0.02, -0.03, 6), np.float64(0.7),
                   np.float64(1.3), disturbance_frequency=np.float64(2.0),
                   viscous_friction=np.float64(0.4), coulomb_friction=np.float64(0.2),
                   payload_mass=np.float64(0.5))
    g = _gains(name, _cfg("chain"), batch)
    with engine.precision():
        gains = engine.gains(name, g)
        passed = make_metrics_fn(engine.plant, engine.controllers[name], engine.task, engine.cfg)
        fixed = make_metrics_fn(engine.plant, engine.controllers[name], engine.task, engine.cfg,
                                fixed_scenario=one)
        batched = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch, *np.shape(x))), one)
        ref = jax.jit(passed)(gains, batched)
        out = jax.jit(fixed)(gains, None)
        with pytest.raises(ValueError, match="scenarios=None exactly when"):
            fixed(gains, batched)
    assert np.isfinite(np.asarray(out.objective)).sum() == batch - 1
    assert_metrics_close(ref, out, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("lanes", [1, 8])
def test_fixed_scenario_kernel_lowers_to_triton(lanes):
    engine = get_engine(_cfg("pallas", "float32", horizon=0.01, lanes=lanes))
    text = lower_for_gpu(engine, "alssa_rbftsm", batch=30, fixed_scenario=True).as_text()
    assert "__gpu$xla.gpu.triton" in text


@pytest.mark.parametrize("lanes", [1, 8])
def test_kernel_fields_compute_only_what_is_read(lanes):
    """fields (a search's: J, divergence, peak torque): the same values as the full kernel for
    those, NaN for the rest (their sums are not computed); an unknown field is named."""
    from alssa_jax.fused_rollout import make_metrics_fn
    from alssa_jax.objective import ObjectiveWeights, metric_fields

    engine = get_engine(_cfg("pallas", lanes=lanes, horizon=0.05))
    name = "alssa_rbftsm"
    g = _gains(name, _cfg("chain"), 5)
    fields = metric_fields(ObjectiveWeights())
    assert fields == ("objective", "diverged", "peak_torque")
    with engine.precision():
        gains = engine.gains(name, g)
        scen = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (5, *np.shape(x))), engine.scenario())
        args = (engine.plant, engine.controllers[name], engine.task, engine.cfg)
        full = jax.jit(make_metrics_fn(*args))(gains, scen)
        part = jax.jit(make_metrics_fn(*args, fields=fields))(gains, scen)
        with pytest.raises(ValueError, match="unknown metrics fields torque"):
            make_metrics_fn(*args, fields=("objective", "torque"))
    np.testing.assert_allclose(part.objective, full.objective, rtol=1e-12)   # another program:
    np.testing.assert_allclose(part.peak_torque, full.peak_torque, rtol=1e-12)  # its rounding
    np.testing.assert_array_equal(part.diverged, full.diverged)
    assert np.all(np.isnan(np.asarray(part.torque_variation)))
    assert np.all(np.isnan(np.asarray(part.steady_mean_error)))


def test_kernel_unroll_runs_the_same_steps():
    """sim.unroll steps a loop iteration in the kernel too (written out: Pallas' Triton lowering
    has no scan unroll), the remainder after the loop: 11 steps at unroll 2 equal unroll 1."""
    g = _gains("gftsm", _cfg("chain"), 3)
    one = get_engine(_cfg("pallas", horizon=0.011)).evaluate("gftsm", g)
    cfg = _cfg("pallas", horizon=0.011)
    two = get_engine(dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, unroll=2))).evaluate("gftsm", g)
    assert_metrics_close(one, two, rtol=1e-11, atol=1e-15)   # another program: its rounding
