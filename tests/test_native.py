"""sim.executor = "native": rollout_metrics' jaxpr emitted as C equals the scan rollout.

The C is generated from the same jaxpr XLA compiles, so the agreement is rounding-level; the
emitter's rules that the rollout does not exercise (while, cond, dot_general, ...) are checked
against JAX on a small function of their own.
"""

import dataclasses
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import assert_metrics_close, three_scenarios
from alssa_jax import jaxpr_to_c, native_rollout, toolchain
from alssa_jax.config import Config, ConfigError, SearchConfig, SimConfig
from alssa_jax.rollout import get_engine
from alssa_jax.search import run_search

CONTROLLERS = ["alssa_rbftsm", "rbf_fntsm", "gftsm"]


def _cfg(executor, precision="float64", horizon=0.15):
    return Config(sim=SimConfig(horizon=horizon, backend="chain", executor=executor,
                                precision=precision))


@pytest.mark.parametrize("controller", CONTROLLERS)
def test_native_matches_scan_rollout(controller):
    """Every metric to 1e-12 in float64; a diverging candidate scores +inf, its neighbours not."""
    scan_cfg, native_cfg = _cfg("scan"), _cfg("native")
    d = len(get_engine(scan_cfg).controllers[controller].gain_names)
    g = np.random.default_rng(1).uniform(0.1, 3.0, (7, d))
    g[2] = 1e5
    ref = get_engine(scan_cfg).evaluate(controller, g)
    out = get_engine(native_cfg).evaluate(controller, g)
    assert np.asarray(ref.diverged)[2] and np.isinf(np.asarray(out.objective)[2])
    assert np.asarray(out.objective).dtype == np.float64 and np.asarray(out.diverged).dtype == bool
    assert_metrics_close(ref, out, 1e-12)


def test_native_float32_and_scenarios():
    """float32, per-rollout scenarios (initial state, disturbance, model error) honoured.

    (rk4 is left out: XLA takes ~40 s to compile its scan reference on 2 cores.)
    """
    scan_cfg, native_cfg = _cfg("scan", "float32", 0.1), _cfg("native", "float32", 0.1)
    g = np.tile([[2.0, 0.4, 0.5, 0.5, 0.5, 0.5]], (3, 1))
    scen = three_scenarios(get_engine(scan_cfg))
    ref = get_engine(scan_cfg).evaluate("alssa_rbftsm", g, scen)
    out = get_engine(native_cfg).evaluate("alssa_rbftsm", g, scen)
    assert np.asarray(out.objective).dtype == np.float32
    assert len(set(np.asarray(out.objective).tolist())) == 3
    assert_metrics_close(ref, out, 2e-5)


def test_search_on_native_equals_scan():
    """The compiled search calls the C through pure_callback: same seed, same result (the
    search program compiled with the native engine's compiler_options).

    (The horizon of the tests above, so the C comes from the cache.)
    """
    search = SearchConfig(population=5, iterations=3, runs=2)
    results = [run_search(get_engine(dataclasses.replace(_cfg(ex), search=search)),
                          optimizer="alssa", seed=3, quiet=True) for ex in ("scan", "native")]
    np.testing.assert_allclose(results[1].best_gains, results[0].best_gains, rtol=1e-12)
    np.testing.assert_allclose(results[1].history_best, results[0].history_best, rtol=1e-12)
    # the programs around the C are compiled without LLVM optimisation; the scan's are not
    assert get_engine(_cfg("native")).compiler_options == native_rollout.COMPILER_OPTIONS
    assert get_engine(_cfg("scan")).compiler_options is None


def test_native_trajectory_matches_scan():
    """Engine.trajectory on the native executor: every sample (one controller: XLA's compile of
    the reference is the cost; divergence is covered by the metrics tests, same jaxpr rules)."""
    scan, native = get_engine(_cfg("scan", horizon=0.05)), get_engine(_cfg("native", horizon=0.05))
    for name, params in [("gftsm", None)]:
        ref, out = scan.trajectory(name, params), native.trajectory(name, params)
        for field in ref._fields:
            a, b = np.asarray(getattr(ref, field)), np.asarray(getattr(out, field))
            assert a.shape == b.shape and b.dtype == a.dtype, field
            np.testing.assert_array_equal(np.isnan(a), np.isnan(b), err_msg=field)
            fin = ~np.isnan(a)
            np.testing.assert_allclose(b[fin], a[fin], rtol=1e-12, atol=1e-12 * np.abs(a[fin]).max(),
                                       err_msg=field)
        assert not np.isnan(np.asarray(out.q)).any()
    built = [k for k in native_rollout._BUILT if k[0] is native.plant and k[-1] == "trajectory"]
    assert len(built) == 1                                  # it ran as C


def _emitter_probe(x, m, k):
    """Uses the emitter rules the rollout does not: while, cond, dot_general, reductions, ..."""
    y = m @ x + jnp.dot(m.T, x) * 0.5                                 # dot_general, transpose
    y = jnp.concatenate([y[::-1][:3], jnp.clip(y[3:], -1.0, 2.0)])      # rev, slice, clamp
    y = jax.lax.dynamic_update_slice(y, jnp.sign(y[:2]) ** -2, (1,))    # integer_pow < 0
    z = jax.lax.switch(k, [lambda v: v + 1.0, lambda v: v * v, lambda v: jnp.tanh(v)], y)
    z = jax.lax.cond(z.sum() > 0, lambda v: v - jnp.max(v), lambda v: jnp.exp(v), z)

    def body(c):
        i, v = c
        return i + 1, v * 0.5 + jnp.min(v)

    _, w = jax.lax.while_loop(lambda c: c[0] < k + 3, body, (jnp.int32(0), z))
    nan = jnp.maximum(w, jnp.where(x > 10.0, jnp.nan, 0.0))            # max propagates NaN
    return w, nan, jnp.prod(w[:2]), jnp.any(w > 0.0), jnp.sign(jnp.zeros(3))


@pytest.mark.parametrize("lanes", [0, None])
def test_emitter_rules_against_jax(lanes):
    """Scalar C and the lanes vectors (rows taking different branches and loop counts)."""
    jax.config.update("jax_enable_x64", True)     # engines re-assert their own precision
    x = jnp.asarray([0.3, -1.2, 0.0, 2.5, 11.0, -0.7])
    m = jnp.asarray(np.random.default_rng(0).normal(size=(6, 6)))
    closed = jax.make_jaxpr(_emitter_probe)(x, m, jnp.int32(0))
    names = {e.primitive.name for e in closed.jaxpr.eqns}
    assert {"dot_general", "cond", "while", "clamp"} <= names
    fn = native_rollout.load(closed, lanes=lanes)
    rows, want = [], []
    for r in range(11):                            # > one vector group, and a partial one
        k, xr, mr = r % 3, x * (1.0 + 0.1 * r), m[::-1] if r % 2 else m
        rows.append(np.concatenate([np.asarray(a, np.float64).reshape(-1) for a in (xr, mr, k)]))
        want.append(np.concatenate([np.asarray(a, np.float64).reshape(-1)
                                    for a in _emitter_probe(xr, mr, jnp.int32(k))]))
    np.testing.assert_allclose(fn(np.stack(rows)), np.stack(want), rtol=1e-13, atol=1e-15)


def _stacked_probe(x):
    """A scan's stacked outputs returned whole, reversed, sliced, transposed and picked."""
    def step(c, _):
        c = jnp.tanh(c * 1.3) + 0.1
        return c, (c, c[0] * 2.0)
    _, (ys, y0) = jax.lax.scan(step, x, None, length=7)
    return ys, y0, ys[::-1], ys[2:5], ys.T, jnp.stack([y0[3], y0[1], y0[1]])


def test_lanes_for_a_batch_takes_the_width_of_the_shortest_modelled_step(monkeypatch):
    """lanes_for(rollouts=, cores=): the register's width, a half, a quarter or scalar C, whichever
    step_us makes shortest (the 16-core H100 host ran 30 rollouts in 1.43 us a step at 8 float32
    lanes against 2.96 at 16); an explicit width and ALSSA_JAX_NATIVE_LANES win; no batch: the
    register's width."""
    monkeypatch.delenv("ALSSA_JAX_NATIVE_LANES", raising=False)
    monkeypatch.setattr(jaxpr_to_c, "default_lanes", lambda dtype: 64 // np.dtype(dtype).itemsize)
    lanes_for = native_rollout.lanes_for
    assert lanes_for(np.float32, rollouts=30, cores=16) == 8      # one round either way: the shorter
    assert lanes_for(np.float32, rollouts=30, cores=2) == 16      # 8 lanes would take two rounds
    assert lanes_for(np.float64, rollouts=30, cores=16) == 4
    assert lanes_for(np.float32, rollouts=960, cores=16) == 16
    assert lanes_for(np.float32) == 16 and lanes_for(np.float32, 4, rollouts=30, cores=16) == 4
    for rollouts, cores in ((30, 16), (30, 2), (960, 16), (7, 1)):
        best = min(native_rollout.step_us("float32", rollouts, w, cores) for w in (16, 8, 4, 0))
        assert native_rollout.step_us("float32", rollouts, lanes_for(np.float32, rollouts=rollouts,
                                                                     cores=cores), cores) == best
    monkeypatch.setenv("ALSSA_JAX_NATIVE_LANES", "16")
    assert lanes_for(np.float32, rollouts=30, cores=16) == 16
    monkeypatch.setattr(jaxpr_to_c, "default_lanes", lambda dtype: 0)
    monkeypatch.delenv("ALSSA_JAX_NATIVE_LANES")
    assert lanes_for(np.float32, rollouts=30, cores=16) == 0      # no SIMD here


def test_scan_split_reads_both_jax_param_layouts():
    """A scan's (consts, carries) counts: from the installed JAX's own equation (JAX 0.11 holds them
    in ``ft_in``; earlier ones name them), and from the older layout written by hand."""
    k = jnp.float32(2.0)

    def f(c0, c1, xs):
        return jax.lax.scan(lambda c, x: ((c[0] + k * x, c[1] * x), c[0]), (c0, c1), xs)

    closed = jax.make_jaxpr(f)(jnp.float32(0.0), jnp.float32(1.0), jnp.ones(4, jnp.float32))
    (eqn,) = [e for e in closed.jaxpr.eqns if e.primitive.name == "scan"]
    consts, carries = jaxpr_to_c._scan_split(eqn.params)
    assert carries == 2 and consts == len(eqn.invars) - 2 - 1    # one xs array
    assert jaxpr_to_c._scan_split({"num_consts": 3, "num_carry": 1, "jaxpr": None}) == (3, 1)


@pytest.mark.parametrize("lanes", [0, None])
def test_scan_stacked_outputs(lanes):
    """Stacked scan outputs copied to `out`: whole ones by one loop (no per-element lines), the
    rest element by element or in runs; all equal JAX's."""
    jax.config.update("jax_enable_x64", True)
    x = jnp.asarray([0.3, -1.2, 0.0])
    closed = jax.make_jaxpr(_stacked_probe)(x)
    source = jaxpr_to_c.emit_c(closed, "f", lanes=lanes)
    assert source.count("for (int64_t j = 0; j < 21; ++j)") == 1     # ys whole: one loop
    assert source.count("for (int64_t j = 0; j < 7; ++j)") == 1      # y0 whole
    assert source.count("for (int64_t j = 0; j < 9; ++j)") == 1      # ys[2:5]: one run
    fn = native_rollout.load(closed, lanes=lanes)
    rows = np.stack([np.asarray(x) * (1.0 + 0.2 * r) for r in range(11)])
    want = np.stack([np.concatenate([np.asarray(a).reshape(-1) for a in _stacked_probe(jnp.asarray(r))])
                     for r in rows])
    np.testing.assert_allclose(fn(rows), want, rtol=1e-13, atol=1e-15)


@pytest.mark.skipif(jaxpr_to_c._vector_isa() is None or jaxpr_to_c._libmvec() is None,
                    reason="no AVX2/AVX-512 or no libmvec here")
def test_a_narrower_vector_calls_the_libmvec_variant_of_its_width():
    """2 float64 lanes (128 bits) call libmvec's SSE4 variant, as the host's full width calls its
    own; before, a call narrower than the register went lane by lane through libm (a round of the
    float32 rollout at 4 lanes: 2.6 us against 1.2 us). Both equal the scalar C."""
    jax.config.update("jax_enable_x64", True)
    x = jnp.asarray([0.3, -1.2, 0.0])
    closed = jax.make_jaxpr(_stacked_probe)(x)
    full = jaxpr_to_c.default_lanes(np.float64)
    assert "_ZGVbN2v_tanh(" in jaxpr_to_c.emit_c(closed, "f", lanes=2)
    letter = jaxpr_to_c.MVEC_ISA_BY_BITS[full * 64]
    assert f"_ZGV{letter}N{full}v_tanh(" in jaxpr_to_c.emit_c(closed, "f", lanes=full)
    assert f"N{2 * full}v_tanh(" not in jaxpr_to_c.emit_c(closed, "f", lanes=2 * full)  # wider: libm
    rows = np.stack([np.asarray(x) * (1.0 + 0.2 * r) for r in range(11)])
    scalar = native_rollout.load(closed, lanes=0)(rows)
    for lanes in (2, full):
        np.testing.assert_allclose(native_rollout.load(closed, lanes=lanes)(rows), scalar,
                                   rtol=1e-14, atol=1e-15)


def test_lanes_equal_scalar_c():
    """The vector build (libmvec transcendentals) against one row a call, every metric."""
    engine = get_engine(_cfg("native"))
    ctrl = engine.controllers["alssa_rbftsm"]
    closed = native_rollout.trace(engine.plant, ctrl, engine.task, np.float64)
    scalar, vector = native_rollout.load(closed, lanes=0), native_rollout.load(closed)
    rows = np.random.default_rng(2).uniform(0.1, 3.0, (11, scalar.n_in))
    rows[:, 6:12] = 0.1                              # q0
    rows[:, 12:18] = 0.0                             # qdot0
    rows[3, :6] = 1e5                                # diverges
    a, b = scalar(rows), vector(rows)
    fin = np.isfinite(a)
    assert not fin[3, :-1].any() and fin[[0, 1, 2, 4]].all()     # the last column: diverged
    np.testing.assert_array_equal(b[:, -1], (np.arange(11) == 3).astype(float))
    np.testing.assert_array_equal(fin, np.isfinite(b))
    np.testing.assert_allclose(b[fin], a[fin], rtol=1e-12, atol=1e-12 * np.abs(a[fin]).max())


def test_unsupported_primitive_is_named():
    closed = jax.make_jaxpr(lambda x: jnp.sort(x))(jnp.zeros(3))
    with pytest.raises(NotImplementedError, match="'sort'"):
        jaxpr_to_c.emit_c(closed, "f")


def test_no_compiler_is_a_config_error(monkeypatch):
    monkeypatch.setenv("CC", "no-such-compiler-xyz")
    with pytest.raises(ConfigError, match="needs a C compiler.*no-such-compiler-xyz"):
        native_rollout.compiler()
    monkeypatch.delenv("CC")
    monkeypatch.setattr(toolchain.shutil, "which", lambda name: None)
    monkeypatch.setattr(native_rollout, "_BUILT", {})
    engine = get_engine(_cfg("native", horizon=0.01))
    with pytest.raises(ConfigError, match="sim.executor = 'native' needs a C compiler"):
        engine.metrics_fn("gftsm")


def test_mjx_backend_is_a_config_error():
    cfg = Config(sim=SimConfig(horizon=0.01, backend="mjx", executor="native"))
    with pytest.raises(ConfigError, match="needs sim.backend = 'chain'"):
        get_engine(cfg).metrics_fn("gftsm")


def test_shared_object_is_cached_by_source(monkeypatch, tmp_path):
    monkeypatch.setenv("ALSSA_JAX_CACHE", str(tmp_path))
    with jax.enable_x64(True):      # float64 whatever ran before (the rtol below is float64's)
        closed = jax.make_jaxpr(lambda x: jnp.exp(x) * 2.0)(jnp.zeros(2, jnp.float64))
    first, second = native_rollout.load(closed), native_rollout.load(closed)
    assert first.compile_seconds > 0.0 and second.compile_seconds == 0.0
    assert first.path == second.path and first.path.parent == tmp_path / "native"
    assert [p.suffix for p in sorted(first.path.parent.iterdir())] == [".c", ".so"]
    np.testing.assert_allclose(second(np.asarray([[0.0, 1.0]])), [[2.0, 2.0 * np.e]], rtol=1e-15)


def test_stop_builds_kills_the_compiler_and_leaves_no_build_folder(monkeypatch, tmp_path):
    """What an interrupted run calls (atexit, and before alssa-tune's hard exit): the C compiler in
    flight is killed with its children, its build folder removed, and no new build starts."""
    import shutil
    import threading

    monkeypatch.setenv("ALSSA_JAX_CACHE", str(tmp_path))
    slow = tmp_path / "slow-cc"
    slow.write_text(f"#!/bin/sh\n[ \"$1\" = --version ] && exec {shutil.which('cc')} --version\n"
                    "sleep 60\n")
    slow.chmod(0o755)
    monkeypatch.setenv("CC", str(slow))
    monkeypatch.setattr(toolchain, "_STOPPED", False)
    errors = []

    def build():
        try:
            native_rollout.compile_c("int f(void) { return 1; }\n")
        except RuntimeError as exc:
            errors.append(str(exc))

    thread = threading.Thread(target=build, daemon=True)
    thread.start()
    for _ in range(200):                                      # until the compiler is running
        if toolchain._BUILDS:
            break
        time.sleep(0.02)
    (proc, folder), = toolchain._BUILDS.values()
    assert folder.is_dir() and folder.name.startswith(".build-")
    start = time.monotonic()
    native_rollout.stop_builds()
    thread.join(5)
    assert not thread.is_alive() and time.monotonic() - start < 3
    assert proc.poll() is not None and not folder.exists()
    assert errors and "failed" in errors[0]
    assert list((tmp_path / "native").iterdir()) == []        # nothing half-built in the cache
    with pytest.raises(RuntimeError, match="exiting"):
        native_rollout.compile_c("int g(void) { return 2; }\n")


def test_stale_build_folders_are_swept(monkeypatch, tmp_path):
    """A build folder of a process that is gone (killed before it could clean up) is removed by
    the next build; one of a live process, and anything not named like a build, are kept."""
    import subprocess

    monkeypatch.setenv("ALSSA_JAX_CACHE", str(tmp_path))
    native = tmp_path / "native"
    native.mkdir()
    gone = subprocess.Popen(["true"])
    gone.wait()
    dead = native / f".build-{gone.pid}-abc"
    live = native / f".build-{os.getppid()}-def"
    other = native / "notes"
    for d in (dead, live, other):
        d.mkdir()
        (d / "rollout.c").write_text("x")
    native_rollout.compile_c("int h(void) { return 3; }\n")
    assert not dead.exists() and live.exists() and other.exists()


def _no_trace(*_args, **_kwargs):
    raise AssertionError("traced: the index entry was not used")


def test_an_engine_finds_its_c_again_without_tracing(monkeypatch, tmp_path):
    """A second engine of the same config (a second run) finds its shared objects by
    Engine.source without tracing a rollout, and gives bitwise the same metrics and trajectory."""
    from alssa_jax.rollout import Engine

    monkeypatch.setenv("ALSSA_JAX_CACHE", str(tmp_path))
    monkeypatch.setattr(native_rollout, "_BUILT", {})
    cfg = _cfg("native", "float32", horizon=0.05)
    gains = np.random.default_rng(3).uniform(0.5, 2.5, (4, 6))
    first = Engine(cfg)
    assert first.source is not None
    metrics, traj = first.evaluate("alssa_rbftsm", gains), first.trajectory("gftsm")
    assert len(list((tmp_path / "native-index").glob("src-*.json"))) == 2

    monkeypatch.setattr(native_rollout, "_BUILT", {})         # as in a new process
    monkeypatch.setattr(native_rollout, "trace", _no_trace)
    second = Engine(cfg)
    again, traj_again = second.evaluate("alssa_rbftsm", gains), second.trajectory("gftsm")
    for a, b in zip((*metrics, *traj), (*again, *traj_again)):
        np.testing.assert_array_equal(a, b)


def test_another_config_a_replaced_plant_or_a_bad_entry_traces_again(monkeypatch, tmp_path):
    from alssa_jax.rollout import Engine

    monkeypatch.setenv("ALSSA_JAX_CACHE", str(tmp_path))
    monkeypatch.setattr(native_rollout, "_BUILT", {})
    cfg = _cfg("native", "float32", horizon=0.05)
    gains = np.full((2, 6), 1.5)
    reference = Engine(cfg).evaluate("alssa_rbftsm", gains)
    traced = []
    real_trace = native_rollout.trace
    monkeypatch.setattr(native_rollout, "trace", lambda *a, **k: traced.append(1) or real_trace(*a, **k))

    def fresh(engine_cfg, **replace):
        monkeypatch.setattr(native_rollout, "_BUILT", {})
        engine = Engine(engine_cfg)
        for name, value in replace.items():
            setattr(engine, name, value)
        return engine

    seeded = cfg.replace(search=dataclasses.replace(cfg.search, seed=7, iterations=3))
    fresh(seeded).evaluate("alssa_rbftsm", gains)             # [search] is not read: found again
    assert traced == []
    other = cfg.replace(tsm=dataclasses.replace(cfg.tsm, gamma=cfg.tsm.gamma * 2))
    fresh(other).evaluate("alssa_rbftsm", gains)
    assert len(traced) == 1                                   # another config: another key
    engine = fresh(cfg, plant=Engine(other).plant)            # replaced after it was built
    assert engine.source is None
    engine.evaluate("alssa_rbftsm", gains)
    assert len(traced) == 2
    for entry in (tmp_path / "native-index").glob("src-*.json"):
        entry.write_text("{not json")
    again = fresh(cfg).evaluate("alssa_rbftsm", gains)        # unreadable entry: traced, rewritten
    assert len(traced) == 3
    np.testing.assert_array_equal(again.objective, reference.objective)
    fresh(cfg).evaluate("alssa_rbftsm", gains)                # and found again
    assert len(traced) == 3
    monkeypatch.setattr(native_rollout, "_package_hash", lambda: None)   # no sources to hash
    fresh(cfg).evaluate("alssa_rbftsm", gains)
    assert len(traced) == 4


def test_the_source_key_covers_what_the_jaxpr_comes_from(monkeypatch):
    """_source_key changes with each thing a rollout's jaxpr or C depends on."""
    from alssa_jax.rollout import Engine

    engine = Engine(_cfg("native", "float32", horizon=0.05))
    plant, ctrl = engine.plant, engine.controllers["alssa_rbftsm"]
    key = lambda **kw: native_rollout._source_key(**{
        "source": engine.source, "plant": plant, "controller": ctrl, "dtype": np.float32,
        "lanes": 8, "kind": "metrics", **kw})
    base = key()
    other_model = Engine(_cfg("native", "float32", horizon=0.05).replace(
        plant=dataclasses.replace(engine.cfg.plant, armature=[0.2] * 6))).plant
    variants = [key(source=engine.source + " "), key(plant=other_model),
                key(controller=engine.controllers["gftsm"]), key(dtype=np.float64), key(lanes=4),
                key(kind="trajectory")]
    assert base not in variants and len(set(variants)) == len(variants)
    monkeypatch.setattr(native_rollout, "_package_hash", lambda: "another version of the code")
    assert key() != base
    from alssa_jax import _platform
    monkeypatch.undo()
    with _platform.building_for("gpu"):
        assert key() != base
    from alssa_jax import chain
    monkeypatch.setattr(chain, "STACK", "concat")
    assert key() != base



def test_the_code_hash_changes_with_any_module(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "a.py").write_text("x = 1\n")
    (tmp_path / "sub" / "b.py").write_text("y = 2\n")
    (tmp_path / "notes.txt").write_text("not code")
    hashes = [native_rollout._hash_tree(tmp_path)]
    (tmp_path / "notes.txt").write_text("still not code")
    assert native_rollout._hash_tree(tmp_path) == hashes[0]
    (tmp_path / "sub" / "b.py").write_text("y = 3\n")                 # a module changed
    hashes.append(native_rollout._hash_tree(tmp_path))
    (tmp_path / "c.py").write_text("")                                # a module added
    hashes.append(native_rollout._hash_tree(tmp_path))
    (tmp_path / "sub" / "b.py").rename(tmp_path / "b.py")             # a module moved
    hashes.append(native_rollout._hash_tree(tmp_path))
    assert len(set(hashes)) == 4
    assert native_rollout._hash_tree(tmp_path / "sub") is None        # nothing to hash: no key
