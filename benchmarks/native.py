"""The native executor (rollout_metrics' jaxpr compiled as C) against the scan rollout, one run.

    python benchmarks/native.py [--horizon 1.0] [--batch 30] [--controller alssa_rbftsm]
        [--repeats 5] [--threads 0,1] [--scalar] [--protocol configs/paper.toml]

Rows: the scan rollout (chain backend, float32 and float64) and the native executor at each
thread count (0 = all cores) in both precisions (with --scalar also its one-rollout-a-call C
build), all through `Engine.evaluate` (so the native rows include the pure_callback round trip; direct_* columns time the C call alone). Also: the C build (trace + emit + cold compile into
an empty cache, in seconds) and the lines of C. One arm-step = one arm advanced one 1 ms step.
The machine load (1-minute average) is recorded before and after every row, and the process CPU
seconds of a call beside its wall seconds (on a shared machine the 1-thread CPU time is the
per-core cost; OpenMP's spin-waiting inflates it for several threads).
Writes benchmarks/results/native-<platform>.json.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import alssa_jax  # noqa: E402  (XLA flags before JAX starts)
import jax  # noqa: E402
import numpy as np  # noqa: E402

from alssa_jax import jaxpr_to_c, native_rollout  # noqa: E402
from alssa_jax.config import Config, SimConfig  # noqa: E402
from alssa_jax.rollout import Engine  # noqa: E402

from _common import environment, shown, table, write_record  # noqa: E402


def _load() -> float:
    return round(os.getloadavg()[0], 2)


def _time(call, repeats: int) -> tuple[float, float]:
    """Median wall seconds and median process CPU seconds (all threads) of one call."""
    jax.block_until_ready(call())                       # warm-up
    walls, cpus = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(call())
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return float(np.median(walls)), float(np.median(cpus))


def measure(executor: str, precision: str, threads: int, args, lanes: int | None = None) -> dict:
    cfg = Config(sim=SimConfig(horizon=args.horizon, backend="chain", executor=executor,
                               precision=precision))
    load_before = _load()
    engine = Engine(cfg)
    ctrl = engine.controllers[args.controller]
    gains = np.random.default_rng(0).uniform(0.5, 2.5, (args.batch, len(ctrl.gain_names)))
    row = {"executor": executor, "precision": precision, "batch": args.batch,
           "horizon_s": args.horizon, "threads": threads or os.cpu_count()}
    if executor == "native":
        row["lanes"] = native_rollout.lanes_for(np.dtype(precision), lanes)
        os.environ["ALSSA_JAX_NATIVE_LANES"] = str(row["lanes"])
    t0 = time.perf_counter()
    out = engine.evaluate(args.controller, gains)
    jax.block_until_ready(out)
    row["first_call_s"] = time.perf_counter() - t0      # XLA compile, or C trace/emit/build/load
    if executor == "native":
        os.environ.pop("ALSSA_JAX_NATIVE_LANES")
        native_rollout.build(engine.plant, ctrl, engine.task, np.dtype(precision),
                             lanes=row["lanes"]).threads = threads
    run_s, cpu_s = _time(lambda: engine.evaluate(args.controller, gains), args.repeats)
    steps = args.batch * cfg.sim.num_steps
    row.update(run_s=run_s, arm_steps_per_s=steps / run_s,
               us_per_arm_step_per_thread=1e6 * run_s * row["threads"] / steps,
               cpu_s=cpu_s, cpu_us_per_arm_step=1e6 * cpu_s / steps)
    if executor == "native":   # the C alone, no JAX around it (packed rows in, packed rows out)
        native = native_rollout.build(engine.plant, ctrl, engine.task, np.dtype(precision),
                                      lanes=row["lanes"])
        scen = engine.scenario()
        leaves = [np.broadcast_to(np.asarray(x, precision).reshape(1, -1), (args.batch, np.size(x)))
                  for x in jax.tree_util.tree_leaves(scen)]
        packed = np.concatenate([gains.astype(precision)] + leaves, axis=1)
        direct_s, direct_cpu_s = _time(lambda: native(packed), args.repeats)
        row.update(direct_arm_steps_per_s=steps / direct_s, direct_cpu_us_per_arm_step=1e6 * direct_cpu_s / steps,
                   direct_equals_engine=bool(np.array_equal(native(packed)[:, 0], np.asarray(out.objective))))
    row.update(finite=int(np.isfinite(np.asarray(out.objective)).sum()),
               load_before=load_before, load_after=_load())
    return row


def build_cost(precision: str, args, lanes: int | None = None) -> dict:
    """Trace + emit + a cold C compile (an empty cache directory) for one controller."""
    engine = Engine(Config(sim=SimConfig(horizon=args.horizon, backend="chain", precision=precision)))
    ctrl = engine.controllers[args.controller]
    t0 = time.perf_counter()
    closed = native_rollout.trace(engine.plant, ctrl, engine.task, np.dtype(precision))
    t1 = time.perf_counter()
    lanes = native_rollout.lanes_for(np.dtype(precision), lanes)
    source = jaxpr_to_c.emit_c(closed, native_rollout.SYMBOL, lanes=lanes)
    t2 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        old = os.environ.get("ALSSA_JAX_CACHE")
        os.environ["ALSSA_JAX_CACHE"] = tmp
        try:
            load_before = _load()
            _, compile_s = native_rollout.compile_c(source)
        finally:
            if old is None:
                os.environ.pop("ALSSA_JAX_CACHE")
            else:
                os.environ["ALSSA_JAX_CACHE"] = old
    return {"precision": precision, "lanes": lanes, "trace_s": t1 - t0, "emit_s": t2 - t1, "cc_s": compile_s,
            "c_lines": source.count("\n"), "cflags": " ".join(native_rollout.CFLAGS),
            "load_before": load_before, "load_after": _load()}


def protocol(config: str, out_dir: Path) -> dict:
    """`alssa-tune --config <config>` on the native executor, process start to files written."""
    import json
    import subprocess

    cmd = [sys.executable, "-m", "alssa_jax.cli", "--config", config, "--set", "sim.backend=chain",
           "--set", "sim.executor=native", "--out", str(out_dir), "--force", "--quiet"]
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parent.parent))
    load_before = _load()
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    row = {"command": " ".join(["alssa-tune", *cmd[3:]]), "returncode": proc.returncode,
           "process_wall_s": wall, "load_before": load_before, "load_after": _load()}
    if proc.returncode == 0:
        result = json.loads((out_dir / "result.json").read_text())
        row.update({k: result[k] for k in ("wall_seconds", "compile_seconds", "run_seconds",
                                           "best_objective", "best_gains", "precision", "iterations",
                                           "population", "horizon")})
    else:
        row["stderr"] = proc.stderr[-500:]
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizon", type=float, default=1.0)
    ap.add_argument("--batch", type=int, default=30)
    ap.add_argument("--controller", default="alssa_rbftsm")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", default="0,1", help="native thread counts (0 = all cores)")
    ap.add_argument("--scalar", action="store_true",
                    help="also the scalar C build (lanes = 0, one rollout a call)")
    ap.add_argument("--precision", default="float32,float64")
    ap.add_argument("--protocol", metavar="CONFIG", default="",
                    help="also time `alssa-tune --config CONFIG` end to end on the native executor")
    args = ap.parse_args(argv)
    precisions = args.precision.split(",")
    rows, builds, protocols = [], [], []

    def save():
        record = {"env": environment(), "controller": args.controller, "rows": rows,
                  "builds": builds, "protocol": protocols, "cc": os.path.basename(native_rollout.compiler() or "")}
        return write_record("native", record)

    lane_modes = [None] + ([0] if args.scalar else [])
    for prec in precisions:
        for lanes in lane_modes:
            builds.append(build_cost(prec, args, lanes))
            print(builds[-1], flush=True)
            save()
    for prec in precisions:
        runs = [("scan", 0, None)] + [("native", int(t), lanes) for lanes in lane_modes
                                     for t in args.threads.split(",")]
        for executor, threads, lanes in runs:
            rows.append(measure(executor, prec, threads, args, lanes))
            print(rows[-1], flush=True)
            save()
    if args.protocol:
        with tempfile.TemporaryDirectory() as tmp:
            protocols.append(protocol(args.protocol, Path(tmp) / "run"))
        print(protocols[-1], flush=True)
    path = save()
    print(table(rows, ["executor", "precision", "lanes", "threads", "first_call_s", "run_s", "arm_steps_per_s",
                       "us_per_arm_step_per_thread", "cpu_us_per_arm_step", "direct_arm_steps_per_s",
                       "direct_cpu_us_per_arm_step", "load_before", "load_after"]))
    print(table(builds, ["precision", "lanes", "trace_s", "emit_s", "cc_s", "c_lines", "load_before"]))
    print(f"wrote {shown(path)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
