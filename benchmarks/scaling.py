"""Scaling of the sharded search over 1, 2, 4, 8 devices (jax.sharding, batch axis sharded).

    python benchmarks/scaling.py [--devices 1,2,4,8] [--runs 32] [--iterations 20] [--horizon 1.0]
        [--set section.key=value ...]

For each device count n <= jax.device_count(): the K-run search (K x N rollouts per iteration,
batch sharded over n devices, optimiser state replicated), its wall time, and the arm-steps/s it
implies. On a CPU host, try it with XLA_FLAGS=--xla_force_host_platform_device_count=8.
Writes benchmarks/results/scaling-<platform>.json.
"""

from __future__ import annotations

import argparse

import alssa_jax  # noqa: E402,F401
import jax  # noqa: E402
import numpy as np  # noqa: E402

from alssa_jax.config import from_overrides  # noqa: E402
from alssa_jax.rollout import Engine  # noqa: E402
from alssa_jax.search import run_search  # noqa: E402
from alssa_jax.sharding import use_devices  # noqa: E402

from _common import environment, shown, table, write_record  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--devices", default="1,2,4,8")
    ap.add_argument("--runs", type=int, default=32)
    ap.add_argument("--iterations", type=int, default=20)
    ap.add_argument("--horizon", type=float, default=1.0)
    ap.add_argument("--set", action="append", default=[])
    args = ap.parse_args(argv)
    data = {"sim": {"horizon": args.horizon}, "search": {"iterations": args.iterations, "runs": args.runs}}
    cfg = from_overrides(data, args.set)
    engine = Engine(cfg)
    rows, reference = [], None
    for n in (int(x) for x in args.devices.split(",")):
        if n > jax.device_count():
            rows.append({"devices": n, "note": f"only {jax.device_count()} visible"})
            continue
        with use_devices(n):
            r = run_search(engine, quiet=True)
        arm_steps = cfg.search.population * cfg.search.iterations * args.runs * cfg.sim.num_steps
        if reference is None:
            reference = r
        rows.append({"devices": n, "compile_s": r.compile_seconds, "run_s": r.run_seconds,
                     "arm_steps_per_s": arm_steps / r.run_seconds,
                     "speedup": rows[0]["run_s"] / r.run_seconds if rows and "run_s" in rows[0] else 1.0,
                     "same_result": bool(np.allclose(r.best_gains, reference.best_gains, rtol=1e-9, atol=0))})
        print(rows[-1], flush=True)
    record = {"env": environment(), "runs": args.runs, "population": cfg.search.population,
              "iterations": args.iterations, "horizon_s": args.horizon, "backend": cfg.sim.backend,
              "precision": cfg.sim.precision, "rows": rows}
    path = write_record("scaling", record)
    print(table(rows, ["devices", "compile_s", "run_s", "arm_steps_per_s", "speedup", "same_result", "note"]))
    print(f"wrote {shown(path)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
