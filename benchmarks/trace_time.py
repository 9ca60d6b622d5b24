"""How long building the search program takes in Python: make_search (the rollouts, the native C
lookup) and tracing it to a jaxpr, before any XLA compile, for a config as alssa-tune resolves it.

    python benchmarks/trace_time.py [--cases gpu:paper,cpu:paper,cpu:smoke:scan] [--repeat 3]
        [--baseline REV]

A case is PLATFORM:CONFIG[:EXECUTOR]: the program is traced for PLATFORM ("gpu" works on a host
without one: alssa_jax._platform.building_for; only the trace is timed, nothing is lowered) with
sim.* = "auto" resolved for it, or sim.executor = EXECUTOR. Each measurement is a fresh process
(JAX's trace caches start empty); the cases and codes alternate, --repeat times. The search is
built without its host callbacks, as benchmarks/gpu_compile_only.py builds it. `--baseline REV`
times REV's code too (a temporary git worktree, the same venv). Tracing is the part of a run's
compile that no cache saves: it is paid by every run, first or second.
Writes benchmarks/results/trace-time-<platform>.json (this host's platform).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from _common import environment, shown, table, write_record
from second_run import codes_to_time, python_path

ROOT = Path(__file__).resolve().parent.parent

PROBE = r"""
import json, sys, time
import alssa_jax, jax, numpy as np
from alssa_jax import auto, search
from alssa_jax.config import load_config
from alssa_jax.rollout import Engine
from alssa_jax._platform import building_for
platform, config, *sets = sys.argv[1:]
with building_for(platform):
    cfg, resolution = auto.resolve(load_config(config, overrides=sets))
    engine = Engine(cfg)
    engine.activate()
    t0 = time.perf_counter()
    fn = search.make_search(engine, cfg.search.controller, cfg.search.optimizer, None,
                            cfg.search.progress_every, stop=None)
    t1 = time.perf_counter()
    keys = jax.vmap(jax.random.PRNGKey)(np.arange(cfg.search.runs))
    bound = np.zeros(len(engine.controllers[cfg.search.controller].gain_names), engine.dtype)
    fn.trace(keys, None, bound, bound, search.strategy_params(cfg, cfg.search.optimizer))
    t2 = time.perf_counter()
print(json.dumps({"resolved": resolution.line(), "make_s": t1 - t0, "trace_s": t2 - t1}))
"""


def one(case: str, code: Path) -> dict:
    platform, config, *rest = case.split(":")
    sets = [f"sim.executor={rest[0]}"] if rest else []
    env = {**os.environ, "PYTHONPATH": python_path(code)}
    with tempfile.TemporaryDirectory() as tmp:   # not the repository: `-c` puts cwd on sys.path
        out = subprocess.run([sys.executable, "-c", PROBE, platform,
                              str(ROOT / "configs" / f"{config}.toml"), *sets],
                             env=env, cwd=tmp, capture_output=True, text=True, timeout=600)
    if out.returncode != 0:
        raise SystemExit(f"trace_time.py: {case} failed: {out.stderr.strip()[-800:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="gpu:paper,cpu:paper,cpu:smoke:scan")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--baseline", default=None, metavar="REV")
    args = ap.parse_args(argv)
    cases = [c for c in args.cases.split(",") if c]
    with contextlib.ExitStack() as stack:
        codes = codes_to_time(stack, args.baseline)
        rows = []
        for k in range(1, args.repeat + 1):
            for case in cases:
                for code, (where, rev) in codes.items():
                    r = one(case, where)
                    rows.append({"case": case, "code": code, "revision": rev, "take": k, **r,
                                 "total_s": r["make_s"] + r["trace_s"]})
                    print(table(rows[-1:], ["case", "code", "take", "make_s", "trace_s"]), flush=True)
    medians = {}
    for case in cases:
        for code in codes:
            takes = [r for r in rows if r["case"] == case and r["code"] == code]
            medians[f"{case} {code}"] = {key: statistics.median(r[key] for r in takes)
                                         for key in ("make_s", "trace_s", "total_s")}
    record = {"env": environment(), "code": {k: rev for k, (_, rev) in codes.items()},
              "repeat": args.repeat, "median_s": medians, "rows": rows}
    path = write_record("trace-time", record)
    print(table([{"case_code": k, **v} for k, v in medians.items()],
                ["case_code", "make_s", "trace_s", "total_s"]))
    print(f"wrote {shown(path)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
