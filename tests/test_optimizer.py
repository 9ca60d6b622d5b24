"""Tests for alssa_jax.optimizer (pass with jax_enable_x64 on or off)."""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from alssa_jax import optimizer as opt
from alssa_jax.registry import OPTIMIZER_NAMES

NATIVE = sorted(opt.STRATEGIES)
ALL = list(OPTIMIZER_NAMES)     # the evosax adapters (cma_es, pso, de) pass the same generic tests


def _params(name, n, t, **kw):
    return dataclasses.replace(opt.get_strategy(name).default_params, population=n, num_iterations=t, **kw)


def _fdt():
    return jnp.result_type(float)


# ----------------------------------------------------------------- objectives


def sphere0(x):
    return jnp.sum(x**2, axis=-1)


def sphere2(x):
    return jnp.sum((x - 2.0) ** 2, axis=-1)


def rastrigin1(x):
    z = x - 1.0
    return 10.0 * z.shape[-1] + jnp.sum(z**2 - 10.0 * jnp.cos(2 * jnp.pi * z), axis=-1)


def rosenbrock(x):
    return jnp.sum(100.0 * (x[:, 1:] - x[:, :-1] ** 2) ** 2 + (1.0 - x[:, :-1]) ** 2, axis=-1)


def nan_right_half(x):
    return jnp.where(x[:, 0] > 0, jnp.nan, jnp.sum((x + 0.5) ** 2, axis=-1))


def inf_right_half(x):
    return jnp.where(x[:, 0] > 0, jnp.inf, jnp.sum((x + 0.5) ** 2, axis=-1))


def all_nan(x):
    return jnp.full(x.shape[:1], jnp.nan)


OBJ = {"sphere0": sphere0, "sphere2": sphere2, "rastrigin": rastrigin1, "rosenbrock": rosenbrock}


@functools.lru_cache(maxsize=None)
def _runner(name, obj):
    return opt.make_minimize(OBJ[obj] if isinstance(obj, str) else obj, opt.get_strategy(name))


@functools.lru_cache(maxsize=None)
def _bench(name, obj, d=10, n=30, t=200, seeds=10):
    """Final best fitness of `seeds` vmapped runs, box [-5, 5]^d."""
    run = _runner(name, obj)
    lo, hi = -5.0 * jnp.ones(d), 5.0 * jnp.ones(d)
    p = _params(name, n, t)
    keys = jax.random.split(jax.random.PRNGKey(2024), seeds)
    return np.array([float(run(k, lo, hi, p)[0].best_fitness) for k in keys])


@functools.lru_cache(maxsize=None)
def _jitted(fn):
    return jax.jit(fn)


# one shape for all Python-loop / scan comparisons, so compilations are shared
LN, LD, LT = 10, 3, 20


def _loop(strategy, objective, key, lo, hi, params):
    """Plain Python ask/tell loop; returns (state, best (T,), food (T, D), all candidates)."""
    ask, tell, f = _jitted(strategy.ask), _jitted(strategy.tell), _jitted(objective)
    state = strategy.init(key, lo, hi, params)
    bests, foods, cands = [], [], []
    for _ in range(params.num_iterations):
        c, state = ask(state, params)
        state = tell(state, c, f(c), params)
        bests.append(state.best_fitness)
        foods.append(state.best_position)
        cands.append(c)
    return state, np.stack(bests), np.stack(foods), np.stack(cands)


# ----------------------------------------------------------------- registry


def test_registry_and_get_strategy():
    assert set(opt.STRATEGIES) == {"alssa", "ssa", "random_search", "alssa_corrected"}
    for name in OPTIMIZER_NAMES:
        s = opt.get_strategy(name)
        assert opt.get_strategy(name) is s and s.name == name
    with pytest.raises(ValueError, match="alssa_corrected"):
        opt.get_strategy("pso2")
    p = opt.ALSSAParams()
    assert (p.population, p.num_iterations, p.w_max, p.w_min, p.b0, p.k0) == (30, 500, 0.9, 0.4, 0.75, 0.2)
    from alssa_jax.registry import ALSSA_DEFAULTS
    assert {k: getattr(p, k) for k in ALSSA_DEFAULTS} == ALSSA_DEFAULTS
    assert opt.SSAParams is opt.RandomSearchParams is opt.SwarmParams


# ----------------------------------------------------------------- equations


def _np_leader_count(t, T, N, rand, b0, k0):
    r = b0 * (math.tan(-math.pi * t / (4 * T) + math.pi / 4) - k0 * rand)
    return int(np.clip(np.round(r * N), 1, N)), r * N


def test_leader_count_eq33():
    rng = np.random.default_rng(0)
    T, N = 200, 30
    checked = 0
    for t in [0, 1, 7, 50, 99, 100, 150, 199, 200]:
        for rand in rng.uniform(size=6):
            want, rn = _np_leader_count(t, T, N, rand, 0.75, 0.2)
            if abs(rn - math.floor(rn) - 0.5) < 1e-4:  # rounding tie: precision-dependent
                continue
            got = int(opt.leader_count(t, T, N, rand, 0.75, 0.2))
            assert got == want, (t, rand)
            checked += 1
    assert checked > 40
    # t = 0: r in [b0 (1 - k0), b0] -> 0.6 N .. 0.75 N leaders; t = T: 1 leader.
    assert int(opt.leader_count(0, T, N, 0.0, 0.75, 0.2)) == round(0.75 * N) == 22
    assert int(opt.leader_count(0, T, N, 1.0, 0.75, 0.2)) == 18
    assert int(opt.leader_count(T, T, N, 0.0, 0.75, 0.2)) == 1
    assert int(opt.leader_count(T, T, N, 1.0, 0.75, 0.2)) == 1
    # decreasing in t for a fixed rand
    ls = np.array([int(opt.leader_count(t, T, N, 0.3, 0.75, 0.2)) for t in range(T + 1)])
    assert np.all(np.diff(ls) <= 0) and ls[0] > 15 and ls[-1] == 1
    # jittable / vmappable in t and rand
    v = jax.jit(jax.vmap(lambda t, r: opt.leader_count(t, T, N, r, 0.75, 0.2)))(jnp.arange(T + 1), jnp.full(T + 1, 0.3))
    np.testing.assert_array_equal(np.asarray(v), ls)


def _np_chain(x, L):
    y = np.array(x, dtype=np.float64)
    for i in range(L, len(y)):
        y[i] = (y[i] + y[i - 1]) / 2
    return y


@pytest.mark.parametrize("L", [1, 2, 5, 9, 10])
def test_follow_chain_eq29_sequential(L):
    x = np.random.default_rng(L).normal(size=(10, 3))
    got = np.asarray(jax.jit(opt.follow_chain)(jnp.asarray(x, _fdt()), L))
    np.testing.assert_allclose(got, _np_chain(x, L), rtol=1e-6, atol=1e-6)
    # a non-sequential (parallel) average would differ: guard against it
    if L < 9:
        par = x.copy()
        par[L:] = (x[L:] + x[L - 1 : -1]) / 2
        assert not np.allclose(got, par, atol=1e-3)


def _np_draws(shape, seed):
    rng = np.random.default_rng(seed)
    return rng.uniform(size=()), rng.uniform(size=shape), rng.uniform(size=shape)


def test_alssa_leader_move_and_update_eq30_33():
    N, D, T, t = 12, 4, 40, 9
    rng = np.random.default_rng(1)
    lo, hi = np.array([-1.0, -2.0, 0.5, -3.0]), np.array([1.0, 2.0, 3.0, 3.0])
    X = rng.uniform(lo - 1, hi + 1, size=(N, D))  # some outside -> clipping exercised
    F = rng.uniform(lo, hi)
    rand_r, rand_x, _ = _np_draws((N, D), 2)
    p = _params("alssa", N, T)
    # eq. 32 on its own
    w = 0.9 - 0.5 * (t / T) ** 2
    got = opt.alssa_leader_move(jnp.asarray(X), jnp.asarray(F), w, jnp.asarray(rand_x))
    np.testing.assert_allclose(np.asarray(got), X + (w * F - X) * rand_x, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(float(opt.inertia_weight(t, T, 0.9, 0.4)), w, rtol=1e-6)
    # full update with explicit draws vs numpy
    L, _ = _np_leader_count(t, T, N, rand_r, 0.75, 0.2)
    moved = X.copy()
    moved[:L] = X[:L] + (w * F - X[:L]) * rand_x[:L]
    want = np.clip(_np_chain(moved, L), lo, hi)
    f = lambda a: jnp.asarray(a, _fdt())
    cand, L_got = jax.jit(opt.alssa_update)(f(X), f(F), f(lo), f(hi), t, p, f(rand_r), f(rand_x))
    assert int(L_got) == L and 1 < L < N
    np.testing.assert_allclose(np.asarray(cand), want, rtol=1e-5, atol=1e-5)


def test_ssa_update_eq26_29():
    N, D, T, t = 9, 3, 30, 4
    rng = np.random.default_rng(3)
    lo, hi = np.array([-1.0, 0.5, -4.0]), np.array([2.0, 3.0, 4.0])
    X = rng.uniform(lo, hi, size=(N, D))
    F = rng.uniform(lo, hi)
    _, c2, c3 = _np_draws((N, D), 4)
    c1 = 2 * math.exp(-((4 * t / T) ** 2))
    L = N // 2
    step = c1 * ((hi - lo) * c2 + lo)
    moved = X.copy()
    moved[:L] = np.where(c3 >= 0.5, F + step, F - step)[:L]
    want = np.clip(_np_chain(moved, L), lo, hi)
    f = lambda a: jnp.asarray(a, _fdt())
    got = jax.jit(opt.ssa_update)(f(X), f(F), f(lo), f(hi), t, _params("ssa", N, T), f(c2), f(c3))
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(float(opt.ssa_c1(t, T)), c1, rtol=1e-6)


def test_alssa_corrected_update():
    N, D, T, t = 10, 3, 30, 5
    rng = np.random.default_rng(5)
    lo, hi = np.array([-1.0, 0.5, -4.0]), np.array([2.0, 3.0, 4.0])
    X = rng.uniform(lo, hi, size=(N, D))
    F = rng.uniform(lo, hi)
    rand_r, rand_x, c2 = _np_draws((N, D), 6)
    w = 0.9 - 0.5 * (t / T) ** 2
    c1 = 2 * math.exp(-((4 * t / T) ** 2))
    L, _ = _np_leader_count(t, T, N, rand_r, 0.75, 0.2)
    moved = X.copy()
    moved[:L] = (X + (F - X) * rand_x + w * c1 * (hi - lo) * (c2 - 0.5))[:L]
    want = np.clip(_np_chain(moved, L), lo, hi)
    f = lambda a: jnp.asarray(a, _fdt())
    got, L_got = jax.jit(opt.alssa_corrected_update)(
        f(X), f(F), f(lo), f(hi), t, _params("alssa_corrected", N, T), f(rand_r), f(rand_x), f(c2)
    )
    assert int(L_got) == L
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-5)


def test_alssa_ask_structure_black_box():
    """From ask's output alone: the first L salps lie on the segments X -> w F
    (eq. 32), the rest obey the sequential chain (eq. 29), and L is within the
    eq. 33 range for that t.  Box contains 0, so eq. 32/29 never leave it."""
    N, D, T = 20, 3, 12
    p = _params("alssa", N, T)
    s = opt.ALSSA
    ask, tell = jax.jit(s.ask), jax.jit(s.tell)
    lo, hi = -5.0 * jnp.ones(D), 5.0 * jnp.ones(D)
    state = s.init(jax.random.PRNGKey(7), lo, hi, p)
    c, state = ask(state, p)
    np.testing.assert_array_equal(np.asarray(c), np.asarray(state.positions))  # t = 0: initial swarm
    state = tell(state, c, sphere2(c), p)
    seen = []
    for t in range(1, T):
        X, F = np.asarray(state.positions, np.float64), np.asarray(state.best_position, np.float64)
        c, state = ask(state, p)
        c = np.asarray(c, np.float64)
        tol = 1e-5 * (1 + np.abs(c))
        chain_ok = np.all(np.abs(c[1:] - (X[1:] + c[:-1]) / 2) <= tol[1:], axis=1)  # row i>=1
        L = N
        while L > 1 and chain_ok[L - 2]:
            L -= 1
        w = 0.9 - 0.5 * (t / T) ** 2
        rho = (c[:L] - X[:L]) / (w * F - X[:L])
        assert np.all(rho > -1e-4) and np.all(rho < 1 + 1e-4)
        tt = math.tan(-math.pi * t / (4 * T) + math.pi / 4)
        lmin = max(1, round(N * 0.75 * (tt - 0.2)) - 1)
        lmax = min(N, round(N * 0.75 * tt) + 1)
        assert lmin <= L <= lmax, (t, L, lmin, lmax)
        seen.append(L)
        state = tell(state, jnp.asarray(c, _fdt()), sphere2(jnp.asarray(c, _fdt())), p)
    assert seen[0] > seen[-1] >= 1


# ----------------------------------------------------------------- ask == pure update + draws


@pytest.mark.parametrize("name", NATIVE)
def test_ask_uses_pure_update(name):
    N, D, T = 8, 3, 20
    s, p = opt.get_strategy(name), _params(name, N, T)
    lo, hi = jnp.array([-1.0, 0.0, -3.0]), jnp.array([1.0, 2.0, 3.0])
    state = s.init(jax.random.PRNGKey(3), lo, hi, p)
    c, state = s.ask(state, p)
    state = s.tell(state, c, rastrigin1(c), p)
    dt, shape = state.positions.dtype, state.positions.shape
    args = (state.positions, state.best_position, lo.astype(dt), hi.astype(dt), state.iteration, p)
    u = lambda k, sh=shape: jax.random.uniform(k, sh, dtype=dt)
    if name == "alssa":
        _, kr, kx = jax.random.split(state.key, 3)
        want, _ = opt.alssa_update(*args, u(kr, ()), u(kx))
    elif name == "ssa":
        _, k2, k3 = jax.random.split(state.key, 3)
        want = opt.ssa_update(*args, u(k2), u(k3))
    elif name == "alssa_corrected":
        _, kr, kx, k2 = jax.random.split(state.key, 4)
        want, _ = opt.alssa_corrected_update(*args, u(kr, ()), u(kx), u(k2))
    else:
        _, k = jax.random.split(state.key)
        want = u(k) * (hi - lo).astype(dt) + lo.astype(dt)
    got, _ = s.ask(state, p)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6, atol=1e-6)
    assert not np.allclose(np.asarray(got), np.asarray(state.positions))


# ----------------------------------------------------------------- generic properties


@pytest.mark.parametrize("name", ALL)
def test_init_and_bounds_hold(name):
    """Optimum far outside the box: every candidate must still be inside."""
    N, D, T = LN, LD, LT
    s, p = opt.get_strategy(name), _params(name, N, T)
    lo, hi = jnp.array([-1.0, 0.5, 2.0]), jnp.array([2.0, 1.0, 6.0])
    st0 = s.init(jax.random.PRNGKey(0), lo, hi, p)
    assert st0.positions.shape == (N, D) and int(st0.iteration) == 0
    assert np.all(np.isinf(np.asarray(st0.fitness))) and np.isinf(float(st0.best_fitness))
    far = lambda x: jnp.sum((x - 10.0) ** 2, axis=-1)
    state, best, food, cands = _loop(s, far, jax.random.PRNGKey(0), lo, hi, p)
    np.testing.assert_array_equal(cands[0], np.asarray(st0.positions))  # t = 0: initial swarm first
    assert int(state.iteration) == T
    assert np.all(cands >= np.asarray(lo)) and np.all(cands <= np.asarray(hi))
    assert np.all(food >= np.asarray(lo)) and np.all(food <= np.asarray(hi))
    assert np.all(np.diff(best) <= 0)
    # not all identical to the initial swarm (the swarm does move)
    assert not np.allclose(cands[-1], cands[0])


@pytest.mark.parametrize("name", ALL)
def test_loop_equals_compiled_loop_and_seed_determinism(name):
    N, D, T = LN, LD, LT
    s, p = opt.get_strategy(name), _params(name, N, T)
    lo, hi = -5.0 * jnp.ones(D), 5.0 * jnp.ones(D)
    key = jax.random.PRNGKey(11)
    st_loop, best, food, _ = _loop(s, rastrigin1, key, lo, hi, p)
    st1, h1 = _runner(name, "rastrigin")(key, lo, hi, p)
    np.testing.assert_allclose(np.asarray(h1.best_fitness), best, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(h1.best_position), food, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(st1.positions), np.asarray(st_loop.positions), rtol=1e-5, atol=1e-5)
    # same seed, a separately built and compiled runner -> bitwise equal
    st2, h2 = opt.make_minimize(rastrigin1, s)(key, lo, hi, p)
    for a, b in zip(jax.tree.leaves((st1, h1)), jax.tree.leaves((st2, h2))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # another seed -> different result
    st3, _ = _runner(name, "rastrigin")(jax.random.PRNGKey(12), lo, hi, p)
    assert not np.array_equal(np.asarray(st3.positions), np.asarray(st1.positions))
    # history is consistent with the final state
    assert float(h1.best_fitness[-1]) == float(st1.best_fitness)
    assert int(st1.iteration) == T
    np.testing.assert_allclose(np.asarray(h1.median_fitness[-1]), np.median(np.asarray(st1.fitness)), rtol=1e-6)


@pytest.mark.parametrize("name", ALL)
def test_vmap_over_seeds_equals_single_runs(name):
    N, D, T = LN, LD, LT
    p = _params(name, N, T)
    lo, hi = -5.0 * jnp.ones(D), 5.0 * jnp.ones(D)
    run = _runner(name, "rastrigin")
    keys = jax.random.split(jax.random.PRNGKey(5), 3)
    stv, hv = jax.vmap(lambda k: run(k, lo, hi, p))(keys)
    # CMA-ES's batched eigendecomposition rounds differently from the single one (float32)
    rtol = 1e-4 if name == "cma_es" else 1e-5
    for i in range(3):
        st, h = run(keys[i], lo, hi, p)
        np.testing.assert_allclose(np.asarray(hv.best_fitness[i]), np.asarray(h.best_fitness), rtol=rtol)
        np.testing.assert_allclose(np.asarray(stv.best_position[i]), np.asarray(st.best_position), rtol=rtol, atol=10 * rtol)


@pytest.mark.parametrize("bad", ["nan", "inf"])
@pytest.mark.parametrize("name", ALL)
def test_failed_evaluations_never_win(name, bad):
    """Candidates with x[0] > 0 return NaN/+inf: the food source must never be one."""
    N, D, T = LN, LD, LT
    s, p = opt.get_strategy(name), _params(name, N, T)
    obj = nan_right_half if bad == "nan" else inf_right_half
    lo, hi = -2.0 * jnp.ones(D), 2.0 * jnp.ones(D)
    state, best, food, cands = _loop(s, obj, jax.random.PRNGKey(4), lo, hi, p)
    assert np.isfinite(float(state.best_fitness))
    assert np.all(np.isfinite(best))  # initial swarm has x0 <= 0 members
    assert np.all(food[:, 0] <= 0)
    assert np.any(cands[..., 0] > 0)  # failures really happened
    np.testing.assert_allclose(best, np.sum((food + 0.5) ** 2, axis=-1), rtol=1e-5)
    # tell maps NaN to +inf in the stored fitness
    f = np.asarray(state.fitness)
    assert not np.any(np.isnan(f))
    np.testing.assert_array_equal(np.isinf(f), np.asarray(state.positions)[:, 0] > 0)


@pytest.mark.parametrize("name", ALL)
def test_all_nan_keeps_best_inf(name):
    N, D, T = 6, 2, 8
    s, p = opt.get_strategy(name), _params(name, N, T)
    lo, hi = jnp.array([-1.0, 1.0]), jnp.array([3.0, 2.0])
    st, h = jax.jit(lambda k: opt.minimize(all_nan, s, k, lo, hi, params=p))(jax.random.PRNGKey(0))
    assert np.all(np.isposinf(np.asarray(h.best_fitness)))
    assert np.all(np.isposinf(np.asarray(h.median_fitness)))
    np.testing.assert_allclose(np.asarray(st.best_position), [1.0, 1.5])  # box centre placeholder
    # positions stay inside the box even with an uninformative food source
    assert np.all(np.asarray(st.positions) >= np.asarray(lo)) and np.all(np.asarray(st.positions) <= np.asarray(hi))


def test_tell_strict_improvement_and_minus_inf():
    s, p = opt.SSA, _params("ssa", 3, 5)
    st = s.init(jax.random.PRNGKey(0), jnp.zeros(2), jnp.ones(2), p)
    c = jnp.array([[0.1, 0.1], [0.2, 0.2], [0.3, 0.3]], _fdt())
    st = s.tell(st, c, jnp.array([jnp.nan, 1.0, 1.0]), p)
    assert float(st.best_fitness) == 1.0 and np.allclose(st.best_position, [0.2, 0.2])
    st = s.tell(st, c[::-1], jnp.array([1.0, 2.0, jnp.inf]), p)  # equal: no change
    assert np.allclose(st.best_position, [0.2, 0.2])
    st = s.tell(st, c, jnp.array([3.0, -jnp.inf, 0.5]), p)  # -inf is not a failure
    assert float(st.best_fitness) == -np.inf and int(st.iteration) == 3


# ----------------------------------------------------------------- driver features


def test_compiles_once_for_new_seed_bounds_and_float_params():
    traces = []

    def counted(x):
        traces.append(1)
        return sphere2(x)

    run = opt.make_minimize(counted, opt.ALSSA)
    p = _params("alssa", 8, 10)
    lo, hi = -5.0 * jnp.ones(3), 5.0 * jnp.ones(3)
    a, _ = run(jax.random.PRNGKey(0), lo, hi, p)
    n_first = len(traces)
    assert n_first >= 1
    b, _ = run(jax.random.PRNGKey(1), lo, hi, p)
    c, _ = run(jax.random.PRNGKey(2), lo - 1.0, hi + 1.0, dataclasses.replace(p, w_max=0.8, b0=0.7))
    assert len(traces) == n_first
    assert run._cache_size() == 1
    assert not np.array_equal(np.asarray(a.positions), np.asarray(b.positions))
    # a new (static) population does recompile
    run(jax.random.PRNGKey(0), lo, hi, dataclasses.replace(p, population=9))
    assert run._cache_size() == 2


def test_pytree_bounds():
    lower = {"a": jnp.array([-1.0, -1.0]), "k": jnp.array(0.0)}
    upper = {"a": jnp.array([1.0, 2.0]), "k": jnp.array(3.0)}
    target = {"a": jnp.array([0.3, 1.5]), "k": jnp.array(2.0)}

    def obj_tree(b):  # b: {"a": (N, 2), "k": (N,)}
        assert b["a"].ndim == 2 and b["k"].ndim == 1
        return jnp.sum((b["a"] - target["a"]) ** 2, -1) + (b["k"] - target["k"]) ** 2

    lo, hi, unravel = opt.flat_bounds(lower, upper)
    assert lo.shape == (3,)
    p = _params("ssa", 12, 60)
    st, h = jax.jit(lambda k: opt.minimize(obj_tree, opt.SSA, k, lower, upper, params=p))(jax.random.PRNGKey(0))
    best = unravel(st.best_position)
    assert set(best) == {"a", "k"} and best["a"].shape == (2,) and best["k"].shape == ()
    assert float(st.best_fitness) < 1e-3
    np.testing.assert_allclose(np.asarray(best["a"]), [0.3, 1.5], atol=0.05)
    # same as the equivalent flat problem (ravel order: a0, a1, k)
    flat_t = jnp.array([0.3, 1.5, 2.0])
    st2, _ = jax.jit(
        lambda k: opt.minimize(lambda x: jnp.sum((x - flat_t) ** 2, -1), opt.SSA, k, lo, hi, params=p)
    )(jax.random.PRNGKey(0))
    np.testing.assert_allclose(np.asarray(st2.best_position), np.asarray(st.best_position), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("every,expect", [(1, list(range(8))), (3, [0, 3, 6, 7])])
def test_progress_callback_inside_compiled_loop(every, expect):
    calls = []
    run = opt.make_minimize(
        sphere2, opt.ALSSA, progress=lambda i, b: calls.append((i, b)), progress_every=every
    )
    _, h = run(jax.random.PRNGKey(0), -5.0 * jnp.ones(2), 5.0 * jnp.ones(2), _params("alssa", 6, 8))
    jax.effects_barrier()
    assert [i for i, _ in calls] == expect
    assert all(isinstance(i, int) and isinstance(b, float) for i, b in calls)
    np.testing.assert_allclose([b for _, b in calls], np.asarray(h.best_fitness)[expect], rtol=1e-6)


# ----------------------------------------------------------------- benchmarks (10-D, N=30, T=200, 10 seeds)


@pytest.mark.parametrize("obj", ["sphere2", "rastrigin", "rosenbrock"])
def test_ssa_beats_random_search(obj):
    ssa, rnd = _bench("ssa", obj), _bench("random_search", obj)
    assert np.median(ssa) < 0.5 * np.median(rnd)
    assert np.mean(ssa < np.median(rnd)) >= 0.8


def test_alssa_literal_paper_behaviour():
    """Eq. 32 pulls leaders toward w F (w < 1), i.e. toward the origin, with no
    exploration step: superb on the sphere centred at 0, no better than random
    search on the sphere centred at 2, where SSA converges."""
    a0 = np.median(_bench("alssa", "sphere0"))    # measured ~1e-27 (f32 and f64)
    a2 = np.median(_bench("alssa", "sphere2"))    # measured ~11.5
    s2 = np.median(_bench("ssa", "sphere2"))      # measured ~8e-12
    r2 = np.median(_bench("random_search", "sphere2"))  # measured ~13-15
    assert a0 < 1e-20
    assert 5.0 < a2 < 20.0
    assert s2 < 1e-6
    assert 5.0 < r2 < 25.0


def test_alssa_corrected_fixes_the_origin_bias():
    c2 = _bench("alssa_corrected", "sphere2")  # measured median ~1e-3
    assert np.median(c2) < 0.1 < 0.01 * np.median(_bench("alssa", "sphere2"))
    for obj in ["rastrigin", "rosenbrock"]:
        assert np.median(_bench("alssa_corrected", obj)) < 0.5 * np.median(_bench("random_search", obj))


# ----------------------------------------------------------------- stop flag


class _StopAfter:
    """is_set() turns true after `n` reads (one read per iteration)."""

    def __init__(self, n):
        self.n, self.reads = n, 0

    def is_set(self):
        self.reads += 1
        return self.reads > self.n


@pytest.mark.parametrize("name", ["ssa", "cma_es"])
def test_stop_ends_minimize_early_also_under_vmap(name):
    N, D, T = LN, LD, LT
    p, lo, hi = _params(name, N, T), -5.0 * jnp.ones(D), 5.0 * jnp.ones(D)
    key = jax.random.PRNGKey(7)
    full_state, full = _runner(name, "rastrigin")(key, lo, hi, p)
    stop = _StopAfter(4)                       # iterations 0..4 run, then stop
    st, h = opt.make_minimize(rastrigin1, opt.get_strategy(name), stop=stop)(key, lo, hi, p)
    assert int(st.iteration) == 5
    assert np.all(np.isnan(np.asarray(h.best_fitness[5:]))) and np.all(np.asarray(h.num_failed[5:]) == -1)
    # never set: the same program gives, bitwise, what the stopped run ran
    st2, h2 = opt.make_minimize(rastrigin1, opt.get_strategy(name), stop=_StopAfter(10**9))(key, lo, hi, p)
    np.testing.assert_array_equal(np.asarray(h.best_fitness[:5]), np.asarray(h2.best_fitness[:5]))
    # and the run without a stop flag to rounding: the flag's callback and cond make another
    # program, which XLA may round an ulp apart (CMA-ES in float64 with XLA:CPU's loop emitters)
    for a, b in zip(jax.tree.leaves((full_state, full)), jax.tree.leaves((st2, h2))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=0)
    # under vmap one flag stops every run at the same iteration
    stop = _StopAfter(2)
    run = opt.make_minimize(rastrigin1, opt.get_strategy(name), stop=stop)
    stv, hv = jax.jit(jax.vmap(lambda k: run(k, lo, hi, p)))(jax.random.split(key, 3))
    assert np.all(np.asarray(stv.iteration) == 3) and stop.reads == 3


def test_num_failed_counts_failures():
    p, lo, hi = _params("random_search", 8, 6), -2.0 * jnp.ones(2), 2.0 * jnp.ones(2)
    st, h = jax.jit(lambda k: opt.minimize(nan_right_half, opt.RANDOM_SEARCH, k, lo, hi, params=p))(
        jax.random.PRNGKey(1))
    assert int(h.num_failed[-1]) == int(np.sum(np.asarray(st.positions)[:, 0] > 0))
    assert 0 < int(np.sum(h.num_failed)) < 6 * 8


# ----------------------------------------------------------------- evosax adapter


@pytest.mark.parametrize("name", ["cma_es", "pso", "de", "de_separable"])
def test_evosax_adapter_bounds_repair_and_progress(name):
    """Candidates are clipped in the unit cube: with the optimum outside the box the best is on
    its face, and every optimiser improves on its uniform initial population."""
    N, D, T = LN, LD, LT
    s, p = opt.get_strategy(name), _params(name, N, T)
    lo, hi = jnp.array([-1.0, 0.5, 2.0]), jnp.array([2.0, 1.0, 6.0])
    far = lambda x: jnp.sum((x - 10.0) ** 2, axis=-1)
    state, best, food, cands = _loop(s, far, jax.random.PRNGKey(2), lo, hi, p)
    assert best[-1] < best[0]
    np.testing.assert_allclose(food[-1], np.asarray(hi), rtol=0.05)
    assert np.any(cands[1:] == np.asarray(hi))                   # clipped onto the face


def test_evosax_population_too_small():
    with pytest.raises(ValueError, match="de: population must be >= 4"):
        opt.get_strategy("de").init(jax.random.PRNGKey(0), jnp.zeros(2), jnp.ones(2), _params("de", 3, 5))


@pytest.mark.parametrize("name", ["cma_es", "pso", "de"])
def test_evosax_algorithm_first_built_inside_a_trace_does_not_leak(name):
    """The cached evosax object is built with concrete arrays even inside a jit trace, so a
    second, different trace that reuses it works (it used to raise UnexpectedTracerError)."""
    from alssa_jax import evosax_strategies

    evosax_strategies._algorithm.cache_clear()
    strategy, params = opt.get_strategy(name), opt.SwarmParams(8, 4)
    sphere = lambda x: jnp.sum(x ** 2, axis=-1)
    for width in (1.0, 2.0):                  # two traces, one cached algorithm object
        run = jax.jit(lambda key: opt.minimize(sphere, strategy, key, -width * jnp.ones(3),
                                               width * jnp.ones(3), params=params))
        state, _ = run(jax.random.PRNGKey(0))
        assert np.isfinite(float(state.best_fitness))


def test_de_separable_changes_few_coordinates_a_trial():
    """de_separable is evosax's DE with CR 0.1 (Storn & Price's setting for separable
    objectives): a trial vector keeps most of its parent's coordinates; plain DE (CR 0.9) few."""
    from alssa_jax import evosax_strategies

    N, D = 16, 40
    lo, hi = -jnp.ones(D), jnp.ones(D)
    sphere = lambda x: jnp.sum(x ** 2, axis=-1)
    kept = {}
    for name in ("de", "de_separable"):
        s, p = opt.get_strategy(name), opt.SwarmParams(N, 3)
        state = s.init(jax.random.PRNGKey(0), lo, hi, p)
        cands, state = s.ask(state, p)                         # iteration 0: the initial swarm
        state = s.tell(state, cands, sphere(cands), p)
        trial, _ = s.ask(state, p)
        parents = evosax_strategies._from_unit(state.inner.population, state)
        kept[name] = float(jnp.mean(jnp.isclose(trial, parents, rtol=0, atol=1e-12)))
    assert evosax_strategies.DE_SEPARABLE["crossover_rate"] == 0.1
    assert kept["de_separable"] > 0.75 and kept["de"] < 0.25, kept


def test_evosax_settings_are_checked():
    from alssa_jax import evosax_strategies

    with pytest.raises(ValueError, match="de: unknown setting.*crossover_rte.*allowed:.*crossover_rate"):
        evosax_strategies.make_strategy("de", crossover_rte=0.1)
    s = evosax_strategies.make_strategy("de", name="de_cr0", crossover_rate=0.0)
    assert s.name == "de_cr0"
