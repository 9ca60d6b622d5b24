"""The full paper search end to end: wall time, compile vs run, and K runs in one batch.

    python benchmarks/protocol.py [--config configs/paper.toml] [--runs 1,32] [--set k=v ...]

"End to end" = building the engine (MJCF -> dynamics), compiling the search, and running all
T iterations of N x K rollouts, on the config's [sim] path ("auto": this host's fastest). Writes benchmarks/results/protocol-<platform>.json.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import alssa_jax as aj  # noqa: E402
import numpy as np  # noqa: E402

from alssa_jax.rollout import Engine  # noqa: E402
from alssa_jax.search import iterations_to_within, run_search  # noqa: E402

from _common import environment, shown, table, write_record  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(Path(__file__).resolve().parent.parent / "configs" / "paper.toml"))
    ap.add_argument("--runs", default="1")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    rows = []
    for runs in (int(k) for k in args.runs.split(",")):
        t0 = time.perf_counter()
        cfg = aj.load_config(args.config, args.set + [f"search.runs={runs}"])
        engine = Engine(cfg)
        build_s = time.perf_counter() - t0
        r = run_search(engine, quiet=args.quiet, label=f"K={runs} ")
        wall = time.perf_counter() - t0
        s = cfg.search
        arm_steps = s.population * s.iterations * runs * cfg.sim.num_steps
        sim = engine.cfg.sim                     # "auto" resolved (alssa_jax/auto.py)
        rows.append({"runs": runs, "backend": sim.backend, "executor": sim.executor,
                     "precision": sim.precision, "resolved": engine.resolution.reason,
                     "unroll": sim.unroll, "population": s.population, "iterations": s.iterations,
                     "horizon_s": cfg.sim.horizon, "build_s": build_s, "compile_s": r.compile_seconds,
                     "run_s": r.run_seconds, "wall_s": wall, "arm_steps_per_s": arm_steps / r.run_seconds,
                     "best_J_mean": float(np.mean(r.best_objective)), "best_J_std": float(np.std(r.best_objective)),
                     "best_J_min": float(np.min(r.best_objective)),
                     "iters_to_1pct_mean": float(np.mean(iterations_to_within(r.history_best))),
                     "best_gains": r.best_gains[int(np.argmin(r.best_objective))].tolist()})
        print(rows[-1], flush=True)
    if len(rows) > 1:
        for r in rows:
            r["wall_vs_first"] = r["wall_s"] / rows[0]["wall_s"]
    record = {"env": environment(), "config": shown(args.config), "overrides": args.set, "rows": rows}
    tag = "-".join(f"K{r['runs']}" for r in rows)
    path = write_record(f"protocol-{tag}-T{rows[0]['iterations']}", record)
    print(table(rows, ["runs", "backend", "executor", "precision", "unroll", "compile_s", "run_s", "wall_s",
                       "arm_steps_per_s", "best_J_min", "best_J_mean"]))
    print(f"wrote {shown(path)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
