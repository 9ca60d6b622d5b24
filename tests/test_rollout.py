"""The closed loop: MJX rollout vs the MuJoCo C reference, physics checks, metrics, batching."""

import ast
import dataclasses
import logging
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import alssa_jax as aj
from alssa_jax import registry
from alssa_jax.config import Config, SimConfig, TSMConfig
from alssa_jax.reference import metrics_list_to_batch, reference_rollout
from alssa_jax.rollout import get_engine, metrics_from_trajectory

from conftest import PAPER_INITIAL, PAPER_TUNED


@pytest.mark.parametrize("controller", ["alssa_rbftsm", "rbf_fntsm", "gftsm"])
def test_mjx_rollout_matches_mujoco_c_loop(short_cfg, controller):
    """Same controller, MuJoCo C + numpy vs MJX + JAX, 0.5 s at 1 kHz, float64.

    Reached (all three controllers, MJX and chain): |dq| <= 2.2e-16 rad, |dqdot| <= 6.7e-16 rad/s,
    |dtau| <= 2.4e-14 N m, |ds| <= 1.3e-15. Asserted: 1e-14 rad, 1e-14 rad/s, 1e-12 N m, 1e-13.
    """
    ref, ref_metrics = reference_rollout(short_cfg, controller)
    short_cfg = short_cfg.replace(sim=dataclasses.replace(short_cfg.sim, backend="mjx"))
    traj = aj.simulate(short_cfg, controller)
    assert traj.q.shape == (500, 6)
    np.testing.assert_allclose(traj.q, ref.q[:, 0], rtol=0, atol=1e-14)
    np.testing.assert_allclose(traj.qvel, ref.qvel[:, 0], rtol=0, atol=1e-14)
    np.testing.assert_allclose(traj.tau, ref.tau[:, 0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(traj.s, ref.s[:, 0], rtol=0, atol=1e-13)
    m = aj.evaluate(short_cfg, controller, np.asarray([list(short_cfg.gains.__dict__[controller].values())]))
    assert m.objective[0] == pytest.approx(ref_metrics[0].objective, rel=1e-9)
    np.testing.assert_allclose(m.steady_max_error[0], ref_metrics[0].steady_max_error, rtol=1e-8)


def test_reference_loop_batches_in_lock_step(short_cfg):
    gains = np.array([PAPER_INITIAL, PAPER_TUNED])
    cfg = dataclasses.replace(short_cfg, sim=SimConfig(horizon=0.2))
    _, batched = reference_rollout(cfg, "alssa_rbftsm", gains, batch=2, record=False)
    _, one = reference_rollout(cfg, "alssa_rbftsm", gains[1], record=False)
    assert batched[1].objective == pytest.approx(one[0].objective, rel=1e-12)
    assert batched[0].objective != pytest.approx(batched[1].objective, rel=1e-6)


def test_perfect_model_converges_to_discretisation_floor(perfect_cfg):
    """No model error, friction or disturbance: e decays from 0.05 rad to the 1 kHz floor."""
    for name in ("alssa_rbftsm", "rbf_fntsm", "gftsm"):
        traj = aj.simulate(perfect_cfg, name)
        late = np.abs(traj.e[-1000:]).max()
        assert np.abs(traj.e[0]).max() == pytest.approx(0.05, abs=1e-12)
        assert late < 2e-4, (name, late)


def _objective_with_sign(sign):
    cfg = Config(sim=SimConfig(horizon=2.0), tsm=TSMConfig(adaptation_sign=sign))
    return aj.evaluate(cfg, "alssa_rbftsm", np.array([PAPER_INITIAL])).objective[0]


def test_adaptive_law_sign():
    """SPEC 3: W_dot = -gamma h s^T lowers J against gamma = 0; the printed + sign raises it."""
    j_minus, j_off, j_plus = (_objective_with_sign(s) for s in (-1.0, 0.0, 1.0))
    assert j_minus < 0.97 * j_off
    assert j_plus > j_off


def test_unstable_gains_score_inf_without_exception(short_cfg):
    gains = np.array([PAPER_INITIAL, [-40.0, 0.4, 0.5, 0.5, 0.5, 0.5], [2.0, 0.4, 0.5, 0.5, 0.5, 5000.0]])
    m = aj.evaluate(short_cfg, "alssa_rbftsm", gains)
    assert np.isfinite(m.objective[0]) and not m.diverged[0]
    assert np.all(np.isinf(m.objective[1:])) and np.all(m.diverged[1:])
    assert np.all(np.isinf(m.steady_max_error[1:]))


def test_trajectory_after_divergence_is_nan(short_cfg):
    traj = aj.simulate(short_cfg, "alssa_rbftsm", [-40.0, 0.4, 0.5, 0.5, 0.5, 0.5])
    assert np.isnan(traj.q[-1]).all()
    assert np.isfinite(traj.q[0]).all()


def test_metrics_mode_equals_trajectory_mode(short_cfg):
    for name in ("alssa_rbftsm", "gftsm"):
        traj = aj.simulate(short_cfg, name)
        engine = get_engine(short_cfg)
        expected = metrics_from_trajectory(traj.e, traj.tau, engine.task.steady_start)
        gains = np.asarray([list(short_cfg.gains.__dict__[name].values())])
        got = aj.evaluate(short_cfg, name, gains)
        assert got.objective[0] == pytest.approx(expected.objective, rel=1e-12)
        for field in ("steady_mean_error", "steady_max_error", "torque_variation", "peak_torque"):
            np.testing.assert_allclose(getattr(got, field)[0], getattr(expected, field), rtol=1e-10)


def test_evaluate_batch_equals_loop_of_single_rollouts(short_cfg):
    rng = np.random.default_rng(0)
    gains = rng.uniform(0.1, 3.0, size=(4, 6))
    batch = aj.evaluate(short_cfg, "alssa_rbftsm", gains)
    for i in range(4):
        single = aj.evaluate(short_cfg, "alssa_rbftsm", gains[i:i + 1])
        assert batch.objective[i] == pytest.approx(single.objective[0], rel=1e-12)
        np.testing.assert_allclose(batch.peak_torque[i], single.peak_torque[0], rtol=1e-12)
    ref = metrics_list_to_batch(reference_rollout(short_cfg, "alssa_rbftsm", gains, batch=4, record=False)[1])
    np.testing.assert_allclose(batch.objective, ref.objective, rtol=1e-9)


def _compilations(caplog, fn) -> int:
    """How many XLA compilations fn() starts (JAX logs one "Compiling ..." line each)."""
    caplog.clear()
    with caplog.at_level(logging.WARNING), jax.log_compiles(True):
        fn()
    return sum("Compiling" in r.getMessage() for r in caplog.records)


def test_second_evaluate_with_new_params_does_not_recompile(short_cfg, caplog):
    engine = get_engine(short_cfg)
    rng = np.random.default_rng(1)
    aj.evaluate(short_cfg, "rbf_fntsm", rng.uniform(0.1, 3.0, size=(3, 6)))
    jitted = engine._jit("metrics", "rbf_fntsm")
    size = jitted._cache_size()

    def again():
        for _ in range(2):
            aj.evaluate(short_cfg, "rbf_fntsm", rng.uniform(0.1, 3.0, size=(3, 6)))

    assert _compilations(caplog, again) == 0      # same batch shape: the cached executable
    assert jitted._cache_size() == size
    # the counter sees a compilation when there is one: a new batch shape compiles once
    new_shape = lambda: aj.evaluate(short_cfg, "rbf_fntsm", rng.uniform(0.1, 3.0, size=(5, 6)))
    assert _compilations(caplog, new_shape) >= 1


def test_engine_cache_keyed_on_content_not_source(short_cfg):
    """One config read from two paths is one engine (the TOML's source line is not part of the key)."""
    a = dataclasses.replace(short_cfg, source="/somewhere/a.toml")
    b = dataclasses.replace(short_cfg, source="/elsewhere/b.toml")
    assert get_engine(a) is get_engine(b)
    assert get_engine(dataclasses.replace(short_cfg, sim=SimConfig(horizon=0.25))) is not get_engine(a)


def test_gains_reject_a_wrong_number_of_columns(short_cfg):
    ctrl = get_engine(short_cfg).controllers["gftsm"]
    with pytest.raises(ValueError, match=r"gftsm gains: expected shape \(\.\.\., 4\)"):
        ctrl.gains(np.ones((3, 6)))
    with pytest.raises(ValueError, match="gftsm gains: unknown k1"):
        ctrl.gains({"alpha": 1.0, "beta": 1.0, "phi": 1.0, "gamma": 1.0, "k1": 2.0})
    assert ctrl.gains(np.ones((3, 4))).phi.shape == (3,)


def test_engine_leaves_global_precision_alone(short_cfg):
    """Building and using float32 and float64 engines does not flip JAX's global x64 flag."""
    before = jax.config.jax_enable_x64
    cfg32 = dataclasses.replace(short_cfg, sim=SimConfig(horizon=0.05, precision="float32"))
    cfg64 = dataclasses.replace(short_cfg, sim=SimConfig(horizon=0.05))
    m32 = get_engine(cfg32).evaluate("gftsm", np.ones((2, 4)))
    m64 = get_engine(cfg64).evaluate("gftsm", np.ones((2, 4)))
    assert (m32.objective.dtype, m64.objective.dtype) == (np.float32, np.float64)
    assert jax.config.jax_enable_x64 == before


def test_scenarios_vmap(short_cfg):
    """A batch over scenarios: no disturbance and a perfect model track better than the paper's."""
    engine = get_engine(short_cfg)
    base = engine.scenario()
    scen = jax.tree_util.tree_map(lambda x: np.stack([x, x]), base)
    scen = scen._replace(disturbance_amplitude=np.array([0.5, 0.0]), model_scale=np.array([0.8, 1.0]))
    m = engine.evaluate("alssa_rbftsm", np.array([PAPER_INITIAL, PAPER_INITIAL]), scen)
    assert m.objective[1] < m.objective[0]


def test_float32_close_to_float64(short_cfg):
    cfg32 = dataclasses.replace(short_cfg, sim=SimConfig(horizon=0.5, precision="float32"))
    m32 = aj.evaluate(cfg32, "alssa_rbftsm", np.array([PAPER_TUNED]))
    m64 = aj.evaluate(short_cfg, "alssa_rbftsm", np.array([PAPER_TUNED]))
    assert m32.objective.dtype == np.float32
    assert m32.objective[0] == pytest.approx(m64.objective[0], rel=1e-4)


@pytest.mark.parametrize("controller", ["alssa_rbftsm", "gftsm"])
def test_chain_backend_rollout_matches_mujoco_c_loop(short_cfg, controller):
    """sim.backend = "chain" (fused RNEA/CRBA) against the same C reference: |dq| <= 2.2e-16 rad."""
    cfg = dataclasses.replace(short_cfg, sim=dataclasses.replace(short_cfg.sim, backend="chain"))
    ref, _ = reference_rollout(cfg, controller)
    traj = aj.simulate(cfg, controller)
    np.testing.assert_allclose(traj.q, ref.q[:, 0], rtol=0, atol=1e-14)
    np.testing.assert_allclose(traj.qvel, ref.qvel[:, 0], rtol=0, atol=1e-14)
    np.testing.assert_allclose(traj.tau, ref.tau[:, 0], rtol=0, atol=1e-12)


def test_no_import_cycles():
    """No alssa_jax module imports (at module or function level) one that imports it back."""
    package = Path(aj.__file__).parent
    graph = {}
    for path in package.glob("*.py"):
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 1:
                deps |= {node.module.split(".")[0]} if node.module else {a.name for a in node.names}
        graph[path.stem] = deps

    def reach(name, seen):
        for dep in graph.get(name, ()):
            if dep not in seen:
                seen.add(dep)
                reach(dep, seen)
        return seen

    assert [name for name in graph if name in reach(name, set())] == []


def test_a_registered_backend_and_executor_are_used(monkeypatch):
    """Adding a backend or an executor is a module + a registry line: the engine loads by name."""
    monkeypatch.setitem(registry.DYNAMICS, "chain_again", "alssa_jax.chain")
    monkeypatch.setitem(registry.EXECUTORS, "scan_again", "alssa_jax.closed_loop")
    gains = np.array([PAPER_INITIAL, PAPER_TUNED])
    sim = SimConfig(horizon=0.02, backend="chain_again", executor="scan_again")
    got = get_engine(Config(sim=sim)).evaluate("alssa_rbftsm", gains)
    ref = get_engine(Config(sim=SimConfig(horizon=0.02, backend="chain"))).evaluate("alssa_rbftsm", gains)
    np.testing.assert_array_equal(got.objective, ref.objective)
    with pytest.raises(ValueError, match="sim.backend: allowed .*'mjx', 'chain'"):
        get_engine(Config(sim=SimConfig(horizon=0.02, backend="featherstone")))


_SHIPPED_PROBE = """
import json, sys
import alssa_jax, numpy as np
from alssa_jax.config import Config, SimConfig
from alssa_jax.rollout import get_engine
engine = get_engine(Config(sim=SimConfig(horizon=0.5, backend="chain", executor="scan", precision="float64")))
m = engine.evaluate("alssa_rbftsm", np.asarray(json.loads(sys.argv[1])))
print(json.dumps({"objective": np.asarray(m.objective).tolist(), "diverged": np.asarray(m.diverged).tolist(),
                  "peak_torque": np.asarray(m.peak_torque).tolist()}))
"""


def test_shipped_xla_optimisation_gives_the_same_metrics():
    """The suite compiles at LLVM -O0 (conftest.TEST_XLA_FLAGS); the same rollout compiled with
    the shipped flags (a subprocess without them) gives the same metrics to 1e-12, +inf and the
    divergence flag included (fast-math honours NaN/Inf at either level)."""
    import json
    import os
    import subprocess
    import sys

    from conftest import TEST_XLA_FLAGS

    gains = [PAPER_INITIAL, [-40.0, 0.4, 0.5, 0.5, 0.5, 0.5], [2.0, 0.4, 0.5, 0.5, 0.5, 5000.0]]
    env = {**os.environ, "XLA_FLAGS": os.environ.get("XLA_FLAGS", "").replace(TEST_XLA_FLAGS, "").strip(),
           "PYTHONPATH": str(Path(__file__).resolve().parent.parent)}
    assert "xla_backend_optimization_level" not in env["XLA_FLAGS"]
    out = subprocess.run([sys.executable, "-c", _SHIPPED_PROBE, json.dumps(gains)], env=env,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    shipped = json.loads(out.stdout.splitlines()[-1])
    engine = get_engine(Config(sim=SimConfig(horizon=0.5, backend="chain", executor="scan",
                                             precision="float64")))
    here = engine.evaluate("alssa_rbftsm", np.asarray(gains))
    assert shipped["diverged"] == [False, True, True] == np.asarray(here.diverged).tolist()
    assert np.isfinite(shipped["objective"][0]) and np.all(np.isinf(shipped["objective"][1:]))
    np.testing.assert_allclose(np.asarray(here.objective), shipped["objective"], rtol=1e-12)
    np.testing.assert_allclose(np.asarray(here.peak_torque)[0], shipped["peak_torque"][0], rtol=1e-12)


def test_loop_emitters_only_on_the_jaxlib_they_were_measured_with(monkeypatch):
    """XLA aborts on a flag it does not know: the loop-emitter flag goes only to the jaxlib
    versions in LOOP_EMITTERS_JAXLIB, never over the user's own setting, and nothing is added
    when the user set fast-math."""
    import jaxlib

    from alssa_jax import _platform

    assert _platform._jaxlib_minor() == tuple(int(v) for v in jaxlib.__version__.split(".")[:2])
    lo, hi = _platform.LOOP_EMITTERS_JAXLIB
    for version, wanted in [(lo, True), ((lo[0], lo[1] - 1), False), (hi, False), (None, False)]:
        monkeypatch.setattr(_platform, "_jaxlib_minor", lambda: version)
        flags = _platform.cpu_flags("")
        assert (_platform.LOOP_EMITTERS_FLAG in flags) == wanted, version
        assert set(_platform.CPU_FAST_MATH_FLAGS) <= set(flags)
    monkeypatch.setattr(_platform, "_jaxlib_minor", lambda: lo)
    assert _platform.LOOP_EMITTERS_FLAG not in _platform.cpu_flags("--xla_cpu_use_fusion_emitters=true")
    assert _platform.cpu_flags("--xla_cpu_enable_fast_math=false") == []
    lo, hi = _platform.GPU_FMA_JAXLIB
    for version, wanted in [(lo, True), ((lo[0], lo[1] - 1), False), (hi, False), (None, False)]:
        monkeypatch.setattr(_platform, "_jaxlib_minor", lambda: version)
        assert (_platform.gpu_flags("") == [_platform.GPU_FMA_FLAG]) == wanted, version
    monkeypatch.setattr(_platform, "_jaxlib_minor", lambda: lo)
    assert _platform.gpu_flags("--xla_backend_extra_options=-nvptx-fma-level=1") == []


def test_the_xla_flags_are_set_before_jax_starts_and_jax_accepts_them():
    """(jaxlib 0.12.1 ended the process on the GPU flag: it is gated by version.) A fresh process: importing alssa_jax appends the CPU and GPU flags, and JAX (which aborts on
    a flag it does not know) compiles and runs with them; the user's own options are kept."""
    code = ("import os, alssa_jax, jax, jax.numpy as jnp; "
            "print(os.environ['XLA_FLAGS']); print(float(jax.jit(lambda x: jnp.sin(x) * x)(2.0)))")
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "ALSSA_JAX_NO_XLA_FLAGS")}
    from alssa_jax import _platform

    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    flags, value = out.stdout.split("\n")[:2]
    lo, hi = _platform.GPU_FMA_JAXLIB
    assert "--xla_cpu_enable_fast_math=true" in flags
    assert ("-nvptx-fma-level=2" in flags) == (lo <= _platform._jaxlib_minor() < hi)
    assert float(value) == pytest.approx(np.sin(2.0) * 2.0, rel=1e-6)
    if not lo <= _platform._jaxlib_minor() < hi:
        return                       # the user's own NVPTX option would end this jaxlib too
    env["XLA_FLAGS"] = "--xla_backend_extra_options=-nvptx-fma-level=0"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0 and "-nvptx-fma-level=2" not in out.stdout, out.stderr
