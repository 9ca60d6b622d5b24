"""Batched rollout throughput: arm-steps/s and compile seconds against batch size.

    python benchmarks/rollouts.py [--horizon 1.0] [--batches 1,30,256,2048,16384,65536]
        [--precision float32,float64] [--unroll 1] [--controller alssa_rbftsm]
        [--backends mjx,chain] [--executors auto,scan,native] [--kernel-lanes 1,8]

One arm-step = one arm advanced by one 1 ms physics step with the controller in the loop.
Backend "pallas" is the one-kernel executor; --kernel-lanes times each of its variants
(sim.kernel_lanes: 1 = a rollout a GPU thread, 8 = a joint a thread). Runs on whatever device
JAX sees; writes benchmarks/results/rollouts[-<tag>]-<platform>.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import alssa_jax  # noqa: E402  (XLA flags before JAX starts)
import jax  # noqa: E402
import numpy as np  # noqa: E402

from alssa_jax.config import Config, ConfigError, SimConfig  # noqa: E402
from alssa_jax.rollout import Engine  # noqa: E402

from _common import compile_metrics, environment, shown, table, write_record  # noqa: E402


def measure(cfg: Config, controller: str, batch: int, repeats: int = 3) -> dict:
    engine = Engine(cfg)
    rng = np.random.default_rng(0)
    gains = rng.uniform(0.5, 2.5, size=(batch, len(engine.controllers[controller].gain_names)))
    with engine.precision(), engine.placement():   # the config's precision, the engine's device
        compiled, g, scen, compile_s = compile_metrics(engine, controller, gains)
        jax.block_until_ready(compiled(g, scen))  # warm-up
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            out = compiled(g, scen)
            jax.block_until_ready(out)
            times.append(time.perf_counter() - t0)
    run_s = float(np.median(times))
    steps = batch * cfg.sim.num_steps
    native_lanes = None
    if engine.cfg.sim.executor == "native":      # rollouts a C vector call runs (0: scalar C)
        from alssa_jax.native_rollout import lanes_for
        native_lanes = lanes_for(engine.dtype, rollouts=batch)
    return {"batch": batch, "backend": cfg.sim.backend, "executor": engine.cfg.sim.executor,
            "kernel_lanes": cfg.sim.kernel_lanes, "kernel_math": cfg.sim.kernel_math,
            "native_lanes": native_lanes,
            "precision": cfg.sim.precision, "unroll": cfg.sim.unroll,
            "horizon_s": cfg.sim.horizon, "compile_s": compile_s, "run_s": run_s,
            "arm_steps_per_s": steps / run_s, "us_per_step": 1e6 * run_s / cfg.sim.num_steps,
            "finite": int(np.isfinite(np.asarray(out.objective)).sum())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizon", type=float, default=1.0)
    ap.add_argument("--batches", default="1,30,256,2048,16384,65536")
    ap.add_argument("--precision", default="float32,float64")
    ap.add_argument("--unroll", default="1")
    ap.add_argument("--controller", default="alssa_rbftsm")
    ap.add_argument("--backends", default="mjx,chain")
    ap.add_argument("--executors", default="auto",
                    help="sim.executor values for backends mjx and chain, e.g. scan,native")
    ap.add_argument("--kernel-lanes", default="1",
                    help="sim.kernel_lanes values to time with backend pallas, e.g. 1,8")
    ap.add_argument("--kernel-math", default="fast",
                    help="sim.kernel_math values to time with backend pallas, e.g. fast,accurate")
    ap.add_argument("--max-seconds", type=float, default=120.0,
                    help="skip larger batches once one run takes longer than this")
    ap.add_argument("--tag", default="")
    args = ap.parse_args(argv)
    rows = []

    def save():   # after every row, so a time-boxed run keeps what it measured
        record = {"env": environment(), "controller": args.controller, "rows": rows}
        return write_record("rollouts" + (f"-{args.tag}" if args.tag else ""), record)

    def ints(flag, text):
        try:
            return [int(x) for x in text.split(",")]
        except ValueError:
            ap.error(f"{flag}: comma-separated whole numbers, got {text!r}")

    lane_values, unrolls = ints("--kernel-lanes", args.kernel_lanes), ints("--unroll", args.unroll)
    batches = ints("--batches", args.batches)
    combos = [(be, ex, lanes, m, p, u) for be in args.backends.split(",")
              for ex in (["auto"] if be == "pallas" else args.executors.split(","))
              for lanes in (lane_values if be == "pallas" else [1])
              for m in (args.kernel_math.split(",") if be == "pallas" else ["fast"])
              for p in args.precision.split(",") for u in unrolls]
    try:   # every bad value is named before any work (the config checks each)
        configs = [Config(sim=SimConfig(horizon=args.horizon, precision=prec, unroll=unroll,
                                        backend=backend, executor=executor, kernel_lanes=lanes,
                                        kernel_math=math))
                   for backend, executor, lanes, math, prec, unroll in combos]
    except ConfigError as exc:
        ap.exit(2, f"{ap.prog}: {exc}\n")
    for cfg in configs:
        sim = cfg.sim
        for batch in batches:
            try:
                row = measure(cfg, args.controller, batch)
            except Exception as exc:  # out of memory, typically; larger batches are skipped
                row = {"batch": batch, "backend": sim.backend, "executor": sim.executor,
                       "kernel_lanes": sim.kernel_lanes, "kernel_math": sim.kernel_math,
                       "precision": sim.precision, "unroll": sim.unroll,
                       "error": type(exc).__name__, "message": str(exc)[:300]}
            rows.append(row)
            print(row, flush=True)
            save()
            if "error" in row or row["run_s"] > args.max_seconds:
                break
    path = save()
    print(table(rows, ["backend", "executor", "kernel_lanes", "kernel_math", "batch", "precision", "unroll", "compile_s", "run_s", "arm_steps_per_s", "us_per_step"]))
    print(f"wrote {shown(path)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
