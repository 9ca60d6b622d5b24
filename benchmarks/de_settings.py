"""Differential evolution's crossover rate and weight on the shifted test functions, 30 seeds each.

    python benchmarks/de_settings.py [--functions rastrigin,rosenbrock] [--crossover 0,0.05,0.1,0.2,0.3]
        [--weight 0.3,0.5,0.7,0.9] [--runs 30] [--dim 10] [--population 30] [--iterations 200]

The scan behind the `de_separable` preset (evosax_strategies.DE_SEPARABLE: CR 0.1, F 0.5,
Storn & Price's setting for separable objectives): every (CR, F) is evosax's DE through
alssa_jax's adapter (the same uniform start, box and clipping as benchmarks/optimisers.py), all
seeds and functions of a setting one vmapped batch. Prints the median, quartiles and the share of
seeds below 0.5 (Rastrigin's next local minimum is 0.995) per function; writes
benchmarks/results/de-settings-<platform>.json.
"""

from __future__ import annotations

import argparse
import sys

import alssa_jax  # noqa: F401  (CPU flags before JAX starts)
import jax
import numpy as np

from alssa_jax import evosax_strategies

from _common import environment, table, write_record  # noqa: E402
from optimisers import function_histories  # noqa: E402


def floats(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x]
    except ValueError:
        sys.exit(f"de_settings.py: expected comma-separated numbers, got {text!r}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--functions", default="rastrigin,rosenbrock")
    ap.add_argument("--crossover", default="0,0.05,0.1,0.2,0.3")
    ap.add_argument("--weight", default="0.3,0.5,0.7,0.9")
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--dim", type=int, default=10)
    ap.add_argument("--population", type=int, default=30)
    ap.add_argument("--iterations", type=int, default=200)
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    fn_names = [f for f in args.functions.split(",") if f]
    rows = []
    for cr in floats(args.crossover):
        for f in floats(args.weight):
            strategy = evosax_strategies.make_strategy(
                "de", name=f"de_cr{cr}_f{f}", crossover_rate=cr, differential_weight=f)
            hists, _, run_s = function_histories(strategy.name, fn_names, args.dim, args.population,
                                                 args.iterations, args.runs, 0, strategy=strategy)
            for fn, h in hists.items():
                final = h[-1]
                rows.append({"function": fn, "crossover_rate": cr, "differential_weight": f,
                             "median": float(np.median(final)),
                             "q1": float(np.quantile(final, 0.25)),
                             "q3": float(np.quantile(final, 0.75)),
                             "below_0.5": float(np.mean(final < 0.5)), "run_s": run_s})
                print({k: (round(v, 6) if isinstance(v, float) else v) for k, v in rows[-1].items()},
                      flush=True)
    path = write_record("de-settings", {"env": environment(), "dim": args.dim, "runs": args.runs,
                                        "population": args.population,
                                        "iterations": args.iterations, "rows": rows})
    print(table(rows, ["function", "crossover_rate", "differential_weight", "median", "q1", "q3",
                       "below_0.5"]))
    print(f"wrote {path.name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
