"""Statistics over seeds for comparing optimisers (numpy + scipy.stats; no JAX).

Inputs are best-so-far histories (T, K): T iterations, K runs (seeds) of one optimiser.
scipy is already installed with JAX (jax and jaxlib require it); its Mann-Whitney U test is the
reference implementation of the rank-sum test, with exact p-values for small samples. It is
imported by rank_sum alone: importing scipy.stats takes 1.5 s, which every alssa-tune run paid
(search imports iterations_to_within from here) though only the optimiser comparison uses it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def iterations_to_within(history_best: np.ndarray, rel: float = 0.01) -> np.ndarray:
    """Per run, the first iteration (0-based) whose best-so-far is within rel of the run's final:
    history (T, K) -> (K,) int. A run whose final is +inf gets 0 (it never improved)."""
    h = np.asarray(history_best, dtype=float)
    final = h[-1]
    return np.array([int(np.argmax(h[:, k] <= final[k] * (1 + rel) if final[k] >= 0
                                   else h[:, k] <= final[k] * (1 - rel)))
                     for k in range(h.shape[1])])


def evaluations_to_target(history_best: np.ndarray, target: float, population: int) -> np.ndarray:
    """Per run, the objective evaluations until best-so-far <= target ((t + 1) N for the first such
    iteration t), NaN if never: (T, K) -> (K,) float."""
    h = np.asarray(history_best, dtype=float)
    hit = h <= target
    first = np.argmax(hit, axis=0)
    return np.where(hit.any(axis=0), (first + 1.0) * population, np.nan)


def _quantiles(x: np.ndarray, qs, axis: int = -1) -> np.ndarray:
    """numpy's linear quantiles of x along axis, except that +inf counts as the largest value
    and never forms 0 * inf (NaN): a quantile on a sample point is that point, and one between a
    value and +inf is +inf. Returns (len(qs), *the other axes)."""
    xs = np.moveaxis(np.sort(np.asarray(x, dtype=float), axis=axis), axis, 0)
    out = []
    for q in qs:
        pos = q * (xs.shape[0] - 1)
        lo = int(np.floor(pos))
        frac = pos - lo
        if frac == 0:
            out.append(xs[lo])
            continue
        low, high = xs[lo], xs[lo + 1]
        with np.errstate(invalid="ignore"):
            out.append(np.where(np.isposinf(high), np.inf, low + (high - low) * frac))
    return np.stack(out)


def quartiles(x: np.ndarray) -> tuple[float, float, float]:
    """(q1, median, q3) of a sample; +inf counts as the largest value."""
    q1, med, q3 = _quantiles(np.asarray(x, dtype=float).reshape(-1), (0.25, 0.5, 0.75))
    return float(q1), float(med), float(q3)


def rank_sum(x: np.ndarray, best: np.ndarray) -> tuple[float, float]:
    """Two-sided Mann-Whitney U (Wilcoxon rank-sum) test of sample x against sample best.

    Returns (p_value, a12): a12 = P(X > B) + P(X = B) / 2, the Vargha-Delaney effect size
    (0.5: no difference; 1: every run of x is worse than every run of best). Identical samples
    give (1.0, 0.5).
    """
    x, best = np.asarray(x, dtype=float), np.asarray(best, dtype=float)
    if np.array_equal(np.sort(x), np.sort(best)):
        return 1.0, 0.5
    # +inf (diverged) ranks last; replace by a finite value larger than every finite one
    finite = np.concatenate([x, best])
    finite = finite[np.isfinite(finite)]
    big = (np.max(np.abs(finite)) + 1.0) * 2.0 if finite.size else 1.0
    xs, bs = np.where(np.isposinf(x), big, x), np.where(np.isposinf(best), big, best)
    from scipy import stats as scipy_stats

    res = scipy_stats.mannwhitneyu(xs, bs, alternative="two-sided")
    return float(res.pvalue), float(res.statistic / (len(x) * len(best)))


def compare(histories: dict[str, np.ndarray], population: int, target: float | None = None,
            rel: float = 0.01) -> list[dict]:
    """One row per optimiser: quartiles of the final value, iterations to within rel of the
    final (median, quartiles), evaluations to target (median over runs that reached it, and how
    many did), and the rank-sum test against the optimiser with the lowest median final."""
    finals = {n: np.asarray(h, dtype=float)[-1] for n, h in histories.items()}
    best_name = min(finals, key=lambda n: (np.median(finals[n]), np.mean(finals[n])))
    rows = []
    for name, h in histories.items():
        q1, med, q3 = quartiles(finals[name])
        its = iterations_to_within(h, rel)
        row = {"optimizer": name, "runs": int(finals[name].size),
               "final_median": med, "final_q1": q1, "final_q3": q3,
               "final_best": float(np.min(finals[name])),
               "iters_to_1pct_median": float(np.median(its)),
               "iters_to_1pct_q1": float(np.quantile(its, 0.25)),
               "iters_to_1pct_q3": float(np.quantile(its, 0.75)),
               "best_of_all": name == best_name}
        if target is not None:
            ev = evaluations_to_target(h, target, population)
            row.update(target=float(target), reached_target=int(np.sum(np.isfinite(ev))),
                       evals_to_target_median=float(np.nanmedian(ev)) if np.isfinite(ev).any() else None)
        p, a12 = rank_sum(finals[name], finals[best_name])
        row.update(p_vs_best=p, a12_vs_best=a12)
        rows.append(row)
    return rows


def _g(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def comparison_markdown(rows: list[dict], title: str = "") -> str:
    """The rows of `compare` as a markdown table."""
    head = ["optimizer", "runs", "median final", "[q1, q3]", "iters to 1 % (median [q1, q3])"]
    has_target = any("target" in r for r in rows)
    if has_target:
        head += ["evals to target (median; reached)"]
    head += ["p vs best (rank-sum)", "A12 vs best"]
    lines = ([f"### {title}", ""] if title else []) + ["| " + " | ".join(head) + " |",
                                                       "|" + "---|" * len(head)]
    for r in rows:
        name = f"**{r['optimizer']}**" if r["best_of_all"] else r["optimizer"]
        cells = [name, str(r["runs"]), _g(r["final_median"]), f"[{_g(r['final_q1'])}, {_g(r['final_q3'])}]",
                 f"{r['iters_to_1pct_median']:.0f} [{r['iters_to_1pct_q1']:.0f}, {r['iters_to_1pct_q3']:.0f}]"]
        if has_target:
            cells.append(f"{_g(r.get('evals_to_target_median'))}; {r.get('reached_target', 0)}/{r['runs']}")
        cells += ["-" if r["best_of_all"] else f"{r['p_vs_best']:.2g}",
                  "-" if r["best_of_all"] else f"{r['a12_vs_best']:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def convergence_bands(problems: dict[str, dict[str, np.ndarray]], path: Path) -> Path:
    """Figure: per problem (one panel each) the median best-so-far against iteration with the
    interquartile band, one line per optimiser; log y where all values are positive."""
    import matplotlib
    from matplotlib.figure import Figure

    del matplotlib
    n = len(problems)
    cols = min(n, 3)
    rows = (n + cols - 1) // cols
    fig = Figure(figsize=(4.6 * cols, 3.4 * rows), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax, (title, hists) in zip(axes, problems.items()):
        positive = True
        for name, h in hists.items():
            h = np.asarray(h, dtype=float)
            q1, med, q3 = _quantiles(h, (0.25, 0.5, 0.75), axis=1)   # +inf: largest, no NaN
            t = np.arange(h.shape[0])
            ax.plot(t, med, label=name)
            ax.fill_between(t, q1, q3, alpha=0.2)
            positive &= bool(np.all(h[np.isfinite(h)] > 0))
        if positive:
            ax.set_yscale("log")
        ax.set_title(title)
        ax.set_xlabel("iteration")
        ax.set_ylabel("best so far (median, IQR)")
    for ax in axes[n:]:
        ax.set_visible(False)
    axes[0].legend(fontsize=8)
    path = Path(path)
    fig.savefig(path, dpi=110)
    return path


__all__ = ["compare", "comparison_markdown", "convergence_bands", "evaluations_to_target",
           "iterations_to_within", "quartiles", "rank_sum"]
