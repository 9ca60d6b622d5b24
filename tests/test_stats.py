"""alssa_jax.stats: the statistics of the optimiser comparison on hand-made histories."""

import subprocess
import sys

import numpy as np
import pytest
from scipy import stats as scipy_stats

from alssa_jax.stats import (compare, comparison_markdown, evaluations_to_target, quartiles,
                             rank_sum)


def test_rank_sum_is_scipys_mann_whitney_with_the_vargha_delaney_effect():
    x = np.array([3.0, 4.0, 5.0, 6.0, 7.5])
    best = np.array([1.0, 2.0, 3.5, 4.5, 0.5, 2.5])
    p, a12 = rank_sum(x, best)
    want = scipy_stats.mannwhitneyu(x, best, alternative="two-sided")
    assert p == pytest.approx(want.pvalue, rel=1e-12)
    # A12 = P(X > B) + P(X = B) / 2 counted pair by pair
    pairs = (x[:, None] > best[None, :]).mean() + 0.5 * (x[:, None] == best[None, :]).mean()
    assert a12 == pytest.approx(pairs, rel=1e-12)


def test_rank_sum_identical_and_separated_samples():
    same = np.array([0.2, 0.1, 0.3])
    assert rank_sum(same, same[::-1]) == (1.0, 0.5)
    worse, better = np.arange(10.0, 20.0), np.arange(10.0)
    p, a12 = rank_sum(worse, better)
    assert a12 == 1.0 and p < 1e-3
    p2, a12_2 = rank_sum(better, worse)
    assert a12_2 == 0.0 and p2 == pytest.approx(p)


def test_rank_sum_diverged_runs_rank_last():
    """+inf (a run whose every candidate diverged) counts as worse than every finite value."""
    best = np.array([1.0, 2.0, 3.0, 4.0])
    x = np.array([np.inf, np.inf, 0.5, np.inf])
    p, a12 = rank_sum(x, best)
    assert a12 == pytest.approx(3 / 4)              # three runs worse than all four, one better
    assert np.isfinite(p) and 0.0 < p <= 1.0


def test_evaluations_to_target_and_quartiles():
    hist = np.array([[5.0, 9.0, 9.0],
                     [2.0, 8.0, 9.0],
                     [1.0, 0.9, 9.0]])             # (T = 3, K = 3), best-so-far
    ev = evaluations_to_target(hist, 1.0, population=30)
    np.testing.assert_array_equal(ev[:2], [90.0, 90.0])
    assert np.isnan(ev[2])                          # never reached
    assert quartiles(np.array([1.0, 2.0, 3.0, 4.0, 5.0])) == (2.0, 3.0, 4.0)
    assert quartiles(np.array([1.0, 2.0, np.inf])) == (1.5, 2.0, np.inf)
    assert quartiles(np.array([1.0, np.inf, np.inf])) == (np.inf, np.inf, np.inf)
    x = np.random.default_rng(0).normal(size=13)
    assert quartiles(x) == pytest.approx(tuple(np.quantile(x, [0.25, 0.5, 0.75])), rel=1e-12)
    from alssa_jax.stats import _quantiles
    h = np.random.default_rng(1).normal(size=(7, 9))
    np.testing.assert_allclose(_quantiles(h, (0.25, 0.5, 0.75), axis=1),
                               np.quantile(h, [0.25, 0.5, 0.75], axis=1), rtol=1e-12)


def test_compare_rows_on_a_hand_made_table():
    good = np.array([[3.0, 3.0, 3.0, 3.0],
                     [1.0, 1.5, 2.0, 2.5],
                     [0.1, 0.2, 0.3, 0.4]])
    bad = np.array([[3.0, 3.0, 3.0, 3.0],
                    [3.0, 3.0, 3.0, 3.0],
                    [2.0, 2.5, np.inf, 2.2]])
    rows = {r["optimizer"]: r for r in compare({"bad": bad, "good": good}, population=10, target=1.0)}
    g, b = rows["good"], rows["bad"]
    assert g["best_of_all"] and not b["best_of_all"]
    assert g["final_median"] == pytest.approx(0.25) and g["final_best"] == 0.1
    assert g["p_vs_best"] == 1.0 and g["a12_vs_best"] == 0.5       # against itself
    assert b["a12_vs_best"] == 1.0 and b["p_vs_best"] < 0.05
    assert g["reached_target"] == 4 and g["evals_to_target_median"] == 30.0   # iterations 1, 2, 2, 2
    assert b["reached_target"] == 0 and b["evals_to_target_median"] is None
    assert g["iters_to_1pct_median"] == 2.0
    table = comparison_markdown(list(rows.values()), title="hand-made")
    assert "**good**" in table and "| bad | 4 |" in table and "0/4" in table


def test_a_run_does_not_import_scipy():
    """scipy.stats (1.5 s to import) is loaded by rank_sum alone, not by every alssa-tune run."""
    code = ("import sys, alssa_jax.search, alssa_jax.cli, alssa_jax.report; "
            "print(any(m == 'scipy.stats' or m.startswith('scipy.stats.') for m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


@pytest.mark.filterwarnings("error")
def test_convergence_bands_figure(tmp_path):
    """One panel a problem, a median line and IQR band an optimiser; +inf runs do not break it."""
    from alssa_jax.stats import convergence_bands

    rng = np.random.default_rng(0)
    hist = np.minimum.accumulate(rng.uniform(0.1, 1.0, (20, 5)), axis=0)
    diverged = hist.copy()
    diverged[:, 0] = np.inf
    path = convergence_bands({"sphere": {"a": hist, "b": hist * 0.5},
                              "tuning": {"a": diverged, "b": -hist}}, tmp_path / "bands.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000
