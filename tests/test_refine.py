"""Gradient refinement: the rollout's gradient against finite differences, and the Adam refiner."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from alssa_jax.config import Config, ConfigError, SearchConfig, SimConfig, from_dict
from alssa_jax.refine import (objective_gradient, refine_gains, refine_markdown, refine_record,
                              scalar_objective)
from alssa_jax.rollout import get_engine

GAINS = {"alssa_rbftsm": [2.0, 0.4, 0.5, 0.5, 0.5, 0.5],
         "rbf_fntsm": [2.0, 0.4, 0.5, 0.5, 0.5, 0.5],
         "gftsm": [2.0, 0.4, 0.5, 0.5]}


def _engine(controller, horizon=0.03):
    d = len(GAINS[controller])
    engine = get_engine(Config(sim=SimConfig(horizon=horizon), search=SearchConfig(
        controller=controller, population=4, iterations=2, lower=(0.1,) * d, upper=(3.0,) * d)))
    engine.activate()          # the tests trace the objective themselves (float64, not order-bound)
    return engine


# The tests that read `_forward_at_fd_points` run on one xdist worker, so each controller's
# program compiles once (`--dist loadgroup`, pyproject.toml).
SHARED = pytest.mark.xdist_group("refine-forward-fd")


@functools.lru_cache(maxsize=None)
def _forward_at_fd_points(controller, surrogate_eps=0.0):
    """Forward-mode (dJ/dg, J) at g and g +- h e_i (2D + 1 points, one compiled vmap), float64,
    30 steps: (h (D,), grads (2D+1, D), values (2D+1,)); row 0 is g."""
    engine = _engine(controller)
    g = np.asarray(GAINS[controller])
    h = 1e-5 * np.maximum(1.0, np.abs(g))
    steps = np.diag(h)
    points = np.concatenate([g[None], g + steps, g - steps])          # (2D + 1, D)
    gv = jax.jit(jax.vmap(objective_gradient(engine, controller, mode="forward",
                                             surrogate_eps=surrogate_eps)))
    grads, values = map(np.asarray, gv(points))
    return h, grads, values


@SHARED
@pytest.mark.parametrize("controller", sorted(GAINS))
def test_gradient_matches_central_differences(controller):
    """float64, 30 steps (no switching of sgn(s) inside +-h): forward mode (the refiner's default)
    == central FD to 1e-4 (max-norm relative). One compiled vmap gives the gradient and the FD
    values. Reverse mode equals forward mode: test_reverse_mode_equals_forward_..."""
    h, grads, values = _forward_at_fd_points(controller)
    d = h.size
    fd = (values[1:d + 1] - values[d + 1:]) / (2 * h)
    grad = grads[0]
    assert np.all(fd != 0) and np.all(np.isfinite(values))
    assert np.max(np.abs(grad - fd)) <= 1e-4 * np.max(np.abs(fd)), (grad, fd)


def test_refine_never_worse_and_inside_the_box():
    engine = _engine("alssa_rbftsm")
    g0 = np.array([2.0, 0.4, 0.5, 0.5, 0.5, 3.0])            # k4 on the upper face
    r = refine_gains(engine, "alssa_rbftsm", g0, steps=4, learning_rate=0.1)
    assert r.history.shape == (5,) and r.history[0] == r.objective_before
    assert r.objective_after < r.objective_before             # J falls with the gains here
    assert r.objective_after == np.min(r.history)             # the best iterate is kept
    assert np.all(r.gains_after >= 0.1) and np.all(r.gains_after <= 3.0)
    m = engine.evaluate("alssa_rbftsm", np.stack([g0, r.gains_after]))
    np.testing.assert_allclose(np.asarray(m.objective), [r.objective_before, r.objective_after],
                               rtol=1e-9)
    names = ("alpha", "beta", "k1", "k2", "k3", "k4")
    rec = refine_record(r, names)
    assert rec["objective_after"] == r.objective_after and rec["steps"] == 4
    assert "Gradient refinement" in refine_markdown(r, names)
    with pytest.raises(ValueError, match="steps must be an integer >= 1"):
        refine_gains(engine, "alssa_rbftsm", g0, steps=0)
    with pytest.raises(ValueError, match=r"shape \(6,\)"):
        refine_gains(engine, "alssa_rbftsm", g0[:4], steps=2)


@pytest.mark.parametrize("key,value,match", [("refine_steps", -1, "search.refine_steps: must be in \\[0,"),
                                             ("refine_learning_rate", 0.0,
                                              "search.refine_learning_rate: must be > 0")])
def test_refine_config_checked(key, value, match):
    with pytest.raises(ConfigError, match=match):
        from_dict({"search": {key: value}})


# -- issue 12: the surrogate sgn of the gradient pass, the torque limit's hinge, checkpointing --

def test_switching_sign_surrogate_primal_and_tangent():
    """Primal: sgn exactly (0 at 0); tangent: tanh(x/eps)'s inside sign_surrogate, 0 outside."""
    import jax.numpy as jnp
    from alssa_jax.joints import PerJoint, sign_surrogate, switching_sign
    jax.config.update("jax_enable_x64", True)
    x = jnp.asarray([-2.0, -1e-3, 0.0, 1e-3, 0.05, 3.0])
    eps = 0.01
    f = lambda v: jnp.sum(switching_sign(v) * jnp.arange(1.0, 7.0))
    with sign_surrogate(eps):
        val, grad = jax.jit(jax.value_and_grad(f))(x)
        per_joint = switching_sign(PerJoint([x[0], x[2], x[4]]))
        assert switching_sign(np.asarray([-1.0, 0.0, 2.0])).tolist() == [-1.0, 0.0, 1.0]  # numpy
    raw_val, raw_grad = jax.jit(jax.value_and_grad(f))(x)
    assert val == raw_val == float(jnp.sum(jnp.sign(x) * jnp.arange(1.0, 7.0)))
    assert np.all(np.asarray(raw_grad) == 0.0)
    tanh_grad = jax.vmap(jax.grad(lambda v: jnp.tanh(v / eps)))(x) * jnp.arange(1.0, 7.0)
    assert np.all(np.isfinite(grad)) and grad[2] == 3.0 / eps
    # 1e-10: at x / eps = 5, 1 - tanh^2 cancels 4 digits, and XLA's tanh differs by an ulp
    # between LLVM optimisation levels (conftest.TEST_XLA_FLAGS)
    np.testing.assert_allclose(np.asarray(grad), np.asarray(tanh_grad), rtol=1e-10, atol=0)
    assert [float(v) for v in per_joint.items] == [-1.0, 0.0, 1.0]
    with pytest.raises(ValueError, match="eps must be >= 0"):
        with sign_surrogate(-1.0):
            pass


@SHARED
def test_surrogate_keeps_every_forward_value():
    """The rollout's J with the surrogate is bitwise the raw J at every point; its gradient is
    finite and differs (eq. 21's eps_n sgn(s) now has a tangent). Refinement with it never
    returns a worse J: test_refine_torque_limited_stays_feasible."""
    _, g_raw, j_raw = _forward_at_fd_points("alssa_rbftsm")
    _, g_s, j_s = _forward_at_fd_points("alssa_rbftsm", surrogate_eps=0.05)
    assert np.array_equal(j_raw, j_s)
    assert np.all(np.isfinite(g_s)) and not np.allclose(g_raw[0], g_s[0])


def _pendulums(p, checkpoint, num_steps=100):
    """64 damped pendulums over num_steps explicit-Euler steps through `scan_steps`: a cheap
    scan (milliseconds to compile) with the rollout's structure. p (2,) -> scalar."""
    from alssa_jax.closed_loop import scan_steps

    def step(c, k):
        q, v = c
        a = -jnp.sin(q) * (1 + 0.1 * jnp.tanh(v)) - 0.05 * v + 0.01 * jnp.cos(0.3 * k)
        return q + 1e-2 * v, v + 1e-2 * a

    q, v = scan_steps(step, (p[0] * jnp.linspace(0.1, 1.0, 64), p[1] * jnp.ones(64)),
                      num_steps, checkpoint=checkpoint)
    return jnp.sum(q ** 2 + 0.5 * v ** 2)


def test_scan_checkpoints_same_values_and_gradient_less_memory():
    """`scan_steps` with checkpoint "step" / "nested" gives the plain scan's value and reverse-
    mode gradient (float64, 1e-12), and XLA's temporaries of the compiled gradient fall:
    none > 2 x step > nested; forward mode (no tape) needs less than reverse with none."""
    jax.config.update("jax_enable_x64", True)
    p = jnp.asarray([0.7, -0.2])
    out, temp = {}, {}
    for c in ("none", "step", "nested"):
        compiled = jax.jit(jax.value_and_grad(lambda p: _pendulums(p, c))).lower(p).compile()
        out[c], temp[c] = compiled(p), compiled.memory_analysis().temp_size_in_bytes
    fwd = jax.jit(jax.jacfwd(lambda p: _pendulums(p, "none"))).lower(p).compile()
    for c in ("step", "nested"):
        np.testing.assert_allclose(float(out[c][0]), float(out["none"][0]), rtol=1e-12)
        np.testing.assert_allclose(np.asarray(out[c][1]), np.asarray(out["none"][1]), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(fwd(p)), np.asarray(out["none"][1]), rtol=1e-12)
    # (JAX 0.11.2: 208 384 B unchecked, 105 456 B a step checkpointed, 25 008 B nested)
    assert temp["none"] > 1.5 * temp["step"] > 0 and temp["step"] > temp["nested"] > 0, temp
    assert fwd.memory_analysis().temp_size_in_bytes < temp["none"]


def _primitives(jaxpr, found):
    """Every primitive's name in jaxpr and its sub-jaxprs (scan bodies, checkpoints, ...)."""
    for eqn in jaxpr.eqns:
        found.append(eqn.primitive.name)
        for v in eqn.params.values():
            for sub in v if isinstance(v, (tuple, list)) else (v,):
                if hasattr(sub, "eqns"):
                    _primitives(sub, found)
                elif hasattr(getattr(sub, "jaxpr", None), "eqns"):
                    _primitives(sub.jaxpr, found)
    return found


@SHARED
def test_reverse_mode_equals_forward_and_the_rollout_is_checkpointed():
    """Through the real rollout (gftsm, float64, 30 steps) reverse mode's gradient equals forward
    mode's (1e-10) and J is the same; refine's checkpoint reaches the rollout's scan: "step"
    checkpoints its body, "nested" scans blocks of checkpointed steps (what they save and that
    they keep the gradient: test_scan_checkpoints_...)."""
    from alssa_jax.refine import compiled_gradient
    engine = _engine("gftsm")
    g = np.asarray(GAINS["gftsm"])
    _, grads, values = _forward_at_fd_points("gftsm")
    grad, j = compiled_gradient(engine, "gftsm", g, checkpoint="none", mode="reverse")(g)
    assert np.all(np.isfinite(grad)) and np.any(np.asarray(grad) != 0)
    np.testing.assert_allclose(np.asarray(grad), grads[0], rtol=1e-10)
    np.testing.assert_allclose(float(j), values[0], rtol=1e-12)
    remat = jax.make_jaxpr(jax.checkpoint(jnp.sin))(1.0).jaxpr.eqns[0].primitive.name
    counts = {}
    for c in ("none", "step", "nested"):
        found = _primitives(jax.make_jaxpr(scalar_objective(engine, "gftsm", checkpoint=c))(g).jaxpr, [])
        counts[c] = (found.count(remat), found.count("scan"))
    assert counts["none"][0] == 0 and counts["step"][0] >= 1, counts
    assert counts["nested"][0] > counts["step"][0] and counts["nested"][1] > counts["step"][1], counts
    with pytest.raises(ValueError, match="checkpoint: allowed none, step, nested"):
        scalar_objective(engine, "gftsm", checkpoint="sqrt")
    with pytest.raises(ValueError, match="checkpoint 'step' applies to mode 'reverse' only"):
        compiled_gradient(engine, "gftsm", g, checkpoint="step", mode="forward")
    with pytest.raises(ValueError, match="mode: allowed forward, reverse; got 'backward'"):
        refine_gains(engine, "gftsm", g, steps=1, mode="backward")


def test_smooth_hinge_and_smooth_fitness():
    """The hinge is a smooth upper bound of max(x, 0) within width ln 2; the gradient pass's
    fitness equals the search's where there is no limit, and is finite across the limit."""
    import jax.numpy as jnp
    from alssa_jax.objective import HINGE_WIDTH, fitness_fn, smooth_fitness_fn, smooth_hinge
    from alssa_jax.types import Metrics
    jax.config.update("jax_enable_x64", True)
    x = jnp.asarray([-1.0, -1e-3, 0.0, 1e-3, 0.5])
    h = np.asarray(smooth_hinge(x))
    assert np.all(h >= np.maximum(np.asarray(x), 0)) and np.all(h - np.maximum(np.asarray(x), 0)
                                                                <= HINGE_WIDTH * np.log(2) + 1e-15)
    peak = jnp.asarray([[[9.0] * 6], [[9.0] * 5 + [10.0]]])          # (2, 1, 6): in, out
    m = Metrics(jnp.asarray([[0.04], [0.03]]), peak[..., 0] * 0, peak[..., 0] * 0, peak * 0, peak,
                jnp.zeros((2, 1), bool))
    cfg = Config()
    assert np.array_equal(np.asarray(smooth_fitness_fn(cfg, 1.0)(m, None)),
                          np.asarray(fitness_fn(cfg)(m, None)))
    smooth, real = (np.asarray(f(m, (9.5,) * 6)) for f in (smooth_fitness_fn(cfg, 1.0), fitness_fn(cfg)))
    assert real[0] == 0.04 and real[1] > 1e20
    np.testing.assert_allclose(smooth, [0.04 + float(smooth_hinge(-0.5 / 9.5)),
                                        0.03 + float(smooth_hinge(0.5 / 9.5))], rtol=1e-12)


def test_refine_torque_limited_stays_feasible():
    """With objective.max_torque the hinge drives the gradient pass; what is kept is judged by the
    real J, so the result is feasible (J < 1e20) and no worse than g0."""
    from alssa_jax.config import ObjectiveConfig
    engine = get_engine(Config(sim=SimConfig(horizon=0.03), objective=ObjectiveConfig(max_torque=60.0),
                               search=SearchConfig(population=4, iterations=2, lower=(0.1,) * 6,
                                                   upper=(30.0,) * 6, log_space=True)))
    engine.activate()
    g0 = np.asarray(GAINS["alssa_rbftsm"]) * 4
    peak = float(np.max(np.asarray(engine.evaluate("alssa_rbftsm", g0[None]).peak_torque)))
    assert peak < 60.0                                       # g0 feasible
    r = refine_gains(engine, "alssa_rbftsm", g0, steps=4, learning_rate=0.2, surrogate_eps=0.05)
    assert r.penalty == 1.0 and r.log_space and r.objective_after <= r.objective_before < 1e20
    assert r.surrogate_eps == 0.05 and r.objective_after == np.min(r.history)
    assert refine_record(r, GAINS)["surrogate_eps"] == 0.05
    m = engine.evaluate("alssa_rbftsm", r.gains_after[None])
    assert float(np.max(np.asarray(m.peak_torque))) <= 60.0
    assert float(np.asarray(m.objective)[0]) == pytest.approx(r.objective_after, rel=1e-9)


@pytest.mark.parametrize("key,value,match", [
    ("refine_surrogate_eps", -0.1, r"search.refine_surrogate_eps: must be finite and >= 0 \(0 = off\)"),
    ("refine_surrogate_eps", float("inf"), "search.refine_surrogate_eps: expected a finite number"),
    ("refine_penalty", -1.0, "search.refine_penalty: must be finite and >= 0"),
    ("refine_checkpoint", "sqrt", "search.refine_checkpoint: allowed 'none', 'step', 'nested'"),
    ("refine_mode", "backward", "search.refine_mode: allowed 'forward', 'reverse'"),
    ("refine_checkpoint", "step", r"search.refine_checkpoint: 'step' applies to search.refine_mode = "
                                  r"\"reverse\" only")])
def test_refine_issue12_config_checked(key, value, match):
    with pytest.raises(ConfigError, match=match):
        from_dict({"search": {key: value}})


def test_checkpoint_names_agree():
    """The one list of checkpoint names (registry) is what the config and the scan accept."""
    from alssa_jax.closed_loop import scan_steps
    from alssa_jax.registry import CHECKPOINTS
    for name in CHECKPOINTS:
        cfg = from_dict({"search": {"refine_checkpoint": name, "refine_mode": "reverse"}})
        assert cfg.search.refine_checkpoint == name
        assert float(scan_steps(lambda c, k: c + 1.0, jnp.asarray(0.0), 5, checkpoint=name)) == 5.0
