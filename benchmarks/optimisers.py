"""Every optimiser, many seeds in one batch: shifted 10-D test functions and the tuning problem.

    python benchmarks/optimisers.py --config configs/optimisers.toml [--out DIR] [--set k=v ...]
        [--functions sphere,rastrigin,rosenbrock,ackley] [--dim 10] [--fn-population 30]
        [--fn-iterations 200] [--skip-tuning] [--skip-functions] [--problems paper,torque_limited]
        [--merge] [--seed-timing first|all]

Functions: each optimiser runs `search.runs` seeds x the listed functions as ONE vmapped batch
(float64, box [-5, 5]^D, optimum at functions.shift(D)); the tuning problem: `run_search` with
the config (its controller, optimizers, population, iterations, runs, horizon). For each problem
the table gives the median and quartiles of the final value, iterations to within 1 % of each
run's final, evaluations to a target and a two-sided Mann-Whitney rank-sum test (p, A12) of
each optimiser against the one with the lowest median. Also the wall time of `runs` seeds
against one seed (same optimiser, tuning problem; the first optimiser, or every one with
--seed-timing all). Writes optimisers-<platform>.json and the
convergence-band figure optimisers-<platform>.png to DIR (default benchmarks/results).
--merge keeps what an earlier record there holds and replaces only the parts run now (each
with its own "env_<part>"), e.g. `--skip-functions --problems torque_limited --merge` adds the
torque-limited comparison to a record of the functions and the paper problem.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import alssa_jax  # noqa: F401  (sets the CPU flags before JAX starts)
import jax
import jax.numpy as jnp
import numpy as np

from alssa_jax import functions, stats
from alssa_jax import optimizer as opt
from alssa_jax.config import to_toml
from alssa_jax.rollout import get_engine
from alssa_jax.search import run_search, strategy_params

from _common import RESULTS, config_or_exit, environment, shown, write_record  # noqa: E402

# value a run must reach for "evaluations to target" (functions); the tuning target is relative
FUNCTION_TARGETS = {"sphere": 1e-6, "rastrigin": 10.0, "rosenbrock": 10.0, "ackley": 1e-3}
TUNING_TARGET_REL = 0.01   # within 1 % of the lowest J any run of any optimiser found
ESTABLISHED = ("cma_es", "pso", "de", "de_separable")


def function_histories(name: str, fn_names: list[str], dim: int, population: int,
                       iterations: int, runs: int, seed: int,
                       strategy: opt.Strategy | None = None) -> tuple[dict, float, float]:
    """Best-so-far histories {function: (T, runs)} of optimiser `name` (or of `strategy`): every
    (function, seed) pair in one vmapped batch. Returns (histories, compile_s, run_s)."""
    fns = [functions.get_function(f) for f in fn_names]

    def objective(x, which):                                 # x (N, D), which: function index
        return jax.lax.switch(which, fns, x)

    strategy = strategy or opt.get_strategy(name)
    params = dict(population=population, num_iterations=iterations)
    params = (opt.ALSSAParams(**params) if name in ("alssa", "alssa_corrected")
              else opt.SwarmParams(**params))
    lo = jnp.full(dim, functions.BOX[0], jnp.float64)
    hi = jnp.full(dim, functions.BOX[1], jnp.float64)

    def one(key, which):
        _, hist = opt.minimize(lambda x: objective(x, which), strategy, key, lo, hi, params=params)
        return hist.best_fitness

    keys = jax.vmap(jax.random.PRNGKey)(seed + jnp.arange(runs))
    which = jnp.repeat(jnp.arange(len(fns)), runs)
    keys = jnp.tile(keys, (len(fns), 1))
    batched = jax.jit(jax.vmap(one))
    t0 = time.perf_counter()
    compiled = batched.lower(keys, which).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    best = np.asarray(jax.block_until_ready(compiled(keys, which)))   # (F * runs, T)
    run_s = time.perf_counter() - t0
    best = best.reshape(len(fns), runs, iterations)
    return {f: best[i].T for i, f in enumerate(fn_names)}, compile_s, run_s


def merge_record(path: Path, new: dict, *, ran_functions: bool, ran: list[str]) -> dict:
    """The earlier record at `path` with the parts run now replaced (functions, tuning keys);
    each part keeps the environment it ran in ("env_functions", "env_<tuning key>")."""
    if not path.exists():
        return new
    old = json.loads(path.read_text())
    env = new["env"]
    if "env_functions" not in old and old.get("functions"):
        old["env_functions"] = old["env"]
    for key in ("tuning", "tuning_torque_limited"):
        if old.get(key) and f"env_{key}" not in old:
            old[f"env_{key}"] = old["env"]
    if ran_functions:
        for key in ("functions", "functions_timing", "goal_100x_below_alssa"):
            old[key] = new[key]
        old["env_functions"] = env
    for key in ran:
        old[key] = new[key]
        old[f"env_{key}"] = env
    old.update(env=env, config=new["config"], resolved_config=new["resolved_config"],
               optimizers=new["optimizers"], runs=new["runs"])
    return old


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/optimisers.toml")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--out", help="directory for the JSON record and the figure")
    ap.add_argument("--functions", default="sphere,rastrigin,rosenbrock,ackley")
    ap.add_argument("--dim", type=int, default=10)
    ap.add_argument("--fn-population", type=int, default=30)
    ap.add_argument("--fn-iterations", type=int, default=200)
    ap.add_argument("--skip-tuning", action="store_true")
    ap.add_argument("--skip-functions", action="store_true")
    ap.add_argument("--problems", default="paper,torque_limited",
                    help="tuning problems to run: paper, torque_limited (comma-separated)")
    ap.add_argument("--merge", action="store_true",
                    help="keep the earlier record's other parts (functions, problems not run)")
    ap.add_argument("--seed-timing", choices=["first", "all"], default="first",
                    help="time `runs` seeds against one seed for the first optimiser or for every one")
    ap.add_argument("--max-torque", type=float, default=9.53,
                    help="N m: the torque-limited tuning problem's objective.max_torque (0: skip it)")
    args = ap.parse_args(argv)
    cfg = config_or_exit(ap, args.config, args.set)
    names = list(cfg.search.optimizers) or [cfg.search.optimizer]
    runs = cfg.search.runs
    fn_names = [] if args.skip_functions else [f for f in args.functions.split(",") if f]
    wanted = [p for p in args.problems.split(",") if p]
    for p in wanted:
        if p not in ("paper", "torque_limited"):
            ap.error(f"--problems: allowed paper, torque_limited; got {p!r}")
    for f in fn_names:
        functions.get_function(f)
    record = {"env": environment(), "config": args.config, "resolved_config": to_toml(cfg, relative_to=Path(__file__).resolve().parent.parent),
              "optimizers": names, "runs": runs, "functions": {}, "tuning": None}
    bands = {}

    # --- shifted test functions (float64) ---
    jax.config.update("jax_enable_x64", True)
    fn_hist = {f: {} for f in fn_names}
    fn_time = {}
    for name in (names if fn_names else []):
        hists, c_s, r_s = function_histories(name, fn_names, args.dim, args.fn_population,
                                             args.fn_iterations, runs, cfg.search.seed)
        fn_time[name] = {"compile_s": c_s, "run_s": r_s}
        for f in fn_names:
            fn_hist[f][name] = hists[f]
        print(f"functions: {name:<16} compile {c_s:5.1f} s  run {r_s:5.2f} s "
              f"({len(fn_names)} x {runs} runs)", flush=True)
    goal = {}
    for f in fn_names:
        rows = stats.compare(fn_hist[f], args.fn_population, target=FUNCTION_TARGETS.get(f))
        record["functions"][f] = {"dim": args.dim, "population": args.fn_population,
                                  "iterations": args.fn_iterations, "rows": rows,
                                  "shift": functions.shift(args.dim).tolist()}
        bands[f"{f} ({args.dim}-D)"] = fn_hist[f]
        print("\n" + stats.comparison_markdown(rows, f"{f}, {args.dim}-D, N = {args.fn_population}, "
                                               f"T = {args.fn_iterations}, {runs} seeds"))
        med = {r["optimizer"]: r["final_median"] for r in rows}
        est = [n for n in ESTABLISHED if n in med]
        if "alssa" in med and est:
            b = min(est, key=lambda n: med[n])
            ratio = med["alssa"] / med[b] if med[b] > 0 else float("inf")
            goal[f] = {"best_established": b, "median": med[b], "alssa_median": med["alssa"],
                       "ratio": ratio, "met_100x": bool(ratio >= 100)}
    record["functions_timing"] = fn_time
    record["goal_100x_below_alssa"] = goal
    if goal:
        print("\nGoal (best established optimiser's median final >= 100x below ALSSA's):")
        for f, g in goal.items():
            print(f"  {f:<11} {g['best_established']:<7} {g['median']:.3g} vs ALSSA {g['alssa_median']:.3g}: "
                  f"{g['ratio']:.3g}x {'met' if g['met_100x'] else 'MISSED'}")

    # --- the tuning problems: the paper's, and the torque-limited one of issue 14 (the commanded
    # peak |tau| <= --max-torque N m, gains in [0.1, 30] searched in log space) ---
    problems = [("paper", "tuning", cfg)] if "paper" in wanted else []
    if args.max_torque > 0 and "torque_limited" in wanted:
        problems.append(("torque_limited", "tuning_torque_limited", cfg.replace(
            objective=dataclasses.replace(cfg.objective, max_torque=(args.max_torque,) * 6),
            search=dataclasses.replace(cfg.search, upper=(30.0,) * len(cfg.search.upper),
                                       log_space=True))))
    for problem, key, pcfg in (problems if not args.skip_tuning else []):
        engine = get_engine(pcfg)
        results = {}
        for name in names:
            r = run_search(engine, optimizer=name, quiet=True)
            results[name] = r
            print(f"tuning: {name:<16} compile {r.compile_seconds:5.1f} s  run {r.run_seconds:6.2f} s",
                  flush=True)
        hists = {n: r.history_best for n, r in results.items()}
        lowest = min(float(np.min(h)) for h in hists.values())
        target = lowest * (1 + TUNING_TARGET_REL)
        rows = stats.compare(hists, cfg.search.population, target=target)
        title = (f"tuning {cfg.search.controller} ({problem}), horizon {cfg.sim.horizon:g} s, "
                 f"N = {cfg.search.population}, T = {cfg.search.iterations}, {runs} seeds")
        print("\n" + stats.comparison_markdown(rows, title))
        by_optimizer = {}
        for name in (names if args.seed_timing == "all" else names[:1]):
            one = run_search(engine, optimizer=name, runs=1, quiet=True)
            by_optimizer[name] = {"runs": runs, "run_s": results[name].run_seconds,
                                  "one_seed_run_s": one.run_seconds,
                                  "ratio": results[name].run_seconds / one.run_seconds}
            t = by_optimizer[name]
            print(f"{runs} seeds vs 1 seed ({name}, tuning): {t['run_s']:.2f} s vs "
                  f"{t['one_seed_run_s']:.2f} s = {t['ratio']:.2f}x", flush=True)
        timing = {"optimizer": names[0], **by_optimizer[names[0]]}
        res = engine.resolution
        record[key] = {"problem": problem, "max_torque": list(pcfg.objective.max_torque),
                        "sim": {"backend": res.backend, "executor": res.executor,
                                "precision": res.precision, "why": res.reason},
                        "upper": list(pcfg.search.upper), "log_space": pcfg.search.log_space,
                        **{"controller": cfg.search.controller, "horizon": cfg.sim.horizon,
                            "population": cfg.search.population,
                            "iterations": cfg.search.iterations, "target": target, "rows": rows,
                            "compile_s": {n: r.compile_seconds for n, r in results.items()},
                            "run_s": {n: r.run_seconds for n, r in results.items()},
                            "seeds_timing": timing, "seeds_timing_by_optimizer": by_optimizer,
                            "best": {n: {"objective": float(np.min(r.best_objective)),
                                         "seed": int(r.seeds[int(np.argmin(r.best_objective))]),
                                         "gains": np.asarray(r.best_gains[int(np.argmin(r.best_objective))]).tolist()}
                                     for n, r in results.items()},
                            "strategy_params": {n: repr(strategy_params(cfg, n)) for n in names}}}
        bands[f"tuning J ({problem}, {cfg.sim.horizon:g} s)"] = hists

    out = Path(args.out) if args.out else RESULTS
    ran = [k for _, k, _ in problems] if not args.skip_tuning else []
    if args.merge:
        record = merge_record(out / f"optimisers-{record['env']['device'].split(':')[0]}.json",
                              record, ran_functions=bool(fn_names), ran=ran)
    path = write_record("optimisers", record, str(out))
    # merged: the figure of the parts run now beside the earlier one, which it would lose
    fig_path = (path.with_name(f"{path.stem}-{'-'.join((['functions'] if fn_names else []) + ran)}.png")
                if args.merge else path.with_suffix(".png"))
    fig = stats.convergence_bands(bands, fig_path)
    print(f"\nwrote {shown(path)} and {shown(fig)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
