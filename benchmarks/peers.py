"""The C-loop peers against the project's rollout, same model, controller and horizon.

    python benchmarks/peers.py [--horizon 1.0] [--batch 30] [--backends mjx,chain]

Peers (numpy controller, MuJoCo C physics, one core):
  c-serial    one rollout at a time (mj_step1 / numpy controller / qfrc_applied / mj_step2)
  c-lockstep  `batch` MjData stepped in lock-step, the controller vectorised over them
Project: the metrics-only rollout, vmapped over `batch`, per dynamics backend.
Each row checks that its J equals the C lock-step peer's J (float64). Writes
benchmarks/results/peers-<platform>.json and prints a table with the protocol time each rate
implies (1.5e8 arm-steps).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import alssa_jax  # noqa: E402,F401
import jax  # noqa: E402
import numpy as np  # noqa: E402

from alssa_jax.config import Config, SimConfig  # noqa: E402
from alssa_jax.reference import reference_rollout  # noqa: E402
from alssa_jax.rollout import Engine  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import environment, table, write_record  # noqa: E402

PROTOCOL_ARM_STEPS = 30 * 500 * 10_000


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizon", type=float, default=1.0)
    ap.add_argument("--batch", type=int, default=30)
    ap.add_argument("--serial-rollouts", type=int, default=3)
    ap.add_argument("--backends", default="mjx,chain")
    ap.add_argument("--precisions", default="float64,float32")
    ap.add_argument("--controller", default="alssa_rbftsm")
    args = ap.parse_args(argv)
    cfg = Config(sim=SimConfig(horizon=args.horizon))
    steps = cfg.sim.num_steps
    rng = np.random.default_rng(0)
    gains = rng.uniform(0.5, 2.5, size=(args.batch, 6))
    rows = []

    t0 = time.perf_counter()
    for i in range(args.serial_rollouts):
        _, serial = reference_rollout(cfg, args.controller, gains[i], record=False)
    dt = time.perf_counter() - t0
    rows.append({"method": "c-serial", "batch": 1, "arm_steps_per_s": args.serial_rollouts * steps / dt})

    t0 = time.perf_counter()
    _, lock = reference_rollout(cfg, args.controller, gains, batch=args.batch, record=False)
    dt = time.perf_counter() - t0
    j_ref = np.array([m.objective for m in lock])
    rows.append({"method": "c-lockstep", "batch": args.batch, "arm_steps_per_s": args.batch * steps / dt,
                 "max_rel_dJ": 0.0})
    rows[0]["max_rel_dJ"] = abs(serial[0].objective - j_ref[args.serial_rollouts - 1]) / j_ref[args.serial_rollouts - 1]

    def save():   # after every row, so a time-boxed run keeps what it measured
        base = rows[1]["arm_steps_per_s"]
        for r in rows:
            if "arm_steps_per_s" in r:
                r["vs_c_lockstep"] = r["arm_steps_per_s"] / base
                r["protocol_min"] = PROTOCOL_ARM_STEPS / r["arm_steps_per_s"] / 60
        record = {"env": environment(), "horizon_s": args.horizon, "controller": args.controller, "rows": rows}
        return write_record("peers", record)

    path = save()
    for backend, prec in [(b, p) for b in args.backends.split(",") for p in args.precisions.split(",")]:
        bcfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, backend=backend, precision=prec))
        try:
            engine = Engine(bcfg)
            engine.evaluate(args.controller, gains)          # compile
            times = []
            for _ in range(3):
                t0 = time.perf_counter()
                m = engine.evaluate(args.controller, gains)
                jax.block_until_ready(m)
                times.append(time.perf_counter() - t0)
        except Exception as exc:  # a backend that cannot build here is a finding, not a stop
            rows.append({"method": f"alssa_jax-{backend}-{prec}", "error": f"{type(exc).__name__}: {str(exc)[:300]}"})
            print(rows[-1], flush=True)
            path = save()
            continue
        j = np.asarray(m.objective)
        rows.append({"method": f"alssa_jax-{backend}-{prec}", "batch": args.batch,
                     "arm_steps_per_s": args.batch * steps / float(np.median(times)),
                     "max_rel_dJ": float(np.max(np.abs(j - j_ref) / j_ref))})
        print(rows[-1], flush=True)
        path = save()
    print(table(rows, ["method", "batch", "arm_steps_per_s", "vs_c_lockstep", "protocol_min", "max_rel_dJ"]))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
