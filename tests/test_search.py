"""The compiled search over batched rollouts."""

import logging

import numpy as np
import pytest

from alssa_jax.config import Config, SearchConfig, SimConfig
from alssa_jax.rollout import get_engine
from alssa_jax.search import iterations_to_within, run_search


@pytest.fixture(scope="module")
def engine():
    return get_engine(Config(sim=SimConfig(horizon=0.2),
                             search=SearchConfig(population=6, iterations=5, runs=2)))


@pytest.mark.parametrize("optimizer", ["alssa", "ssa", "random_search", "alssa_corrected"])
def test_search_runs_and_keeps_bounds(engine, optimizer):
    r = run_search(engine, optimizer=optimizer, quiet=True)
    assert r.best_gains.shape == (2, 6) and r.history_best.shape == (5, 2)
    assert np.all(r.best_gains >= 0.1) and np.all(r.best_gains <= 3.0)
    assert np.all(np.diff(r.history_best, axis=0) <= 0)            # best-so-far never worsens
    np.testing.assert_allclose(r.history_best[-1], r.best_objective)
    assert np.all(np.isfinite(r.best_objective))
    # the food source's J is reproduced by evaluating it afresh
    m = engine.evaluate("alssa_rbftsm", r.best_gains)
    np.testing.assert_allclose(np.asarray(m.objective), r.best_objective, rtol=1e-9)


def test_same_seed_same_result_and_no_recompile(engine, caplog):
    a = run_search(engine, optimizer="ssa", seed=3, quiet=True)
    import jax
    with caplog.at_level(logging.DEBUG, logger="jax"), jax.log_compiles(True):
        b = run_search(engine, optimizer="ssa", seed=3, quiet=True)
        c = run_search(engine, optimizer="ssa", seed=11, quiet=True)
    compiles = [r for r in caplog.records if "Compiling" in r.getMessage() or "compil" in r.getMessage().lower()]
    assert compiles == [], [r.getMessage() for r in compiles]
    assert b.compile_seconds == 0.0 and c.compile_seconds == 0.0
    np.testing.assert_array_equal(a.best_gains, b.best_gains)
    np.testing.assert_array_equal(a.history_best, b.history_best)
    assert not np.array_equal(a.best_gains, c.best_gains)


def test_k_runs_in_one_batch_equal_separate_runs(engine):
    both = run_search(engine, optimizer="alssa", seed=0, runs=2, quiet=True)
    second = run_search(engine, optimizer="alssa", seed=1, runs=1, quiet=True)
    np.testing.assert_allclose(both.best_gains[1], second.best_gains[0], rtol=1e-9)
    np.testing.assert_allclose(both.history_best[:, 1], second.history_best[:, 0], rtol=1e-9)


def test_unstable_candidates_score_inf_and_never_win():
    """Bounds that admit k4 up to 6000 (k4 dt > 2: discrete-time unstable): the search goes on."""
    cfg = Config(sim=SimConfig(horizon=0.2), search=SearchConfig(
        population=10, iterations=3, optimizer="random_search",
        lower=(0.1,) * 6, upper=(3.0, 3.0, 3.0, 3.0, 3.0, 6000.0)))
    engine = get_engine(cfg)
    r = run_search(engine, quiet=True)
    m = engine.evaluate("alssa_rbftsm", r.history_food[:, 0])
    assert np.all(np.isfinite(r.best_objective))
    assert np.isfinite(np.asarray(m.objective)).all()
    # some candidates did diverge
    rng_gains = np.random.default_rng(0).uniform(cfg.search.lower, cfg.search.upper, (10, 6))
    assert np.isinf(np.asarray(engine.evaluate("alssa_rbftsm", rng_gains).objective)).any()


def test_progress_callback_fires_inside_the_loop(engine, capsys):
    run_search(engine, optimizer="alssa", seed=1, quiet=False, label="t ")
    err = capsys.readouterr().err
    assert "5/5" in err and "best J" in err and "it/s" in err


def test_iterations_to_within():
    hist = np.array([[10.0, 5.0], [2.0, 5.0], [1.005, 4.0], [1.0, 4.0]])
    np.testing.assert_array_equal(iterations_to_within(hist, 0.01), [2, 2])
    np.testing.assert_array_equal(iterations_to_within(hist, 0.0), [3, 2])
