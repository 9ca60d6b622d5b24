"""The controllers' SPEC 4 metrics at fixed gains beside the paper's Tables 3-4 (no search).

    python benchmarks/accuracy.py [--config configs/paper.toml] [--set section.key=value ...]

Rows: GFTSM, RBF-FNTSM and ALSSA-RBFTSM at the config's (initial) gains, and ALSSA-RBFTSM at
the paper's tuned gains (alpha 2.7, beta 1.8, k1..k4 = 0.1, 0.8, 1.4, 1.5). Writes
benchmarks/results/accuracy-<platform>.json and prints markdown tables.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import alssa_jax as aj  # noqa: E402
import numpy as np  # noqa: E402

from alssa_jax.report import PAPER_TABLE3, PAPER_TABLE4, label  # noqa: E402
from alssa_jax.rollout import get_engine, metrics_from_trajectory  # noqa: E402

from _common import config_or_exit, environment, shown, write_record  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default=str(Path(__file__).resolve().parent.parent / "configs" / "paper.toml"))
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--tag", default="")
    args = ap.parse_args(argv)
    cfg = config_or_exit(ap, args.config, args.set)
    engine = get_engine(cfg)
    rows = [("gftsm", None), ("rbf_fntsm", None), ("alssa_rbftsm", None),
            ("alssa_rbftsm", cfg.gains.paper_tuned)]
    record, metrics = [], {}
    for name, gains in rows:
        key = name + (":paper-tuned gains" if gains else ":initial gains")
        traj = aj.simulate(cfg, name, gains)
        m = metrics_from_trajectory(traj.e, traj.tau, engine.task.steady_start)
        metrics[key] = m
        record.append({"controller": key, **{f: np.asarray(getattr(m, f)).tolist() for f in m._fields}})
    lines = [f"Horizon {cfg.sim.horizon:g} s, dt {cfg.sim.dt:g} s, {cfg.sim.precision}, armature "
             f"{cfg.plant.armature[0]:g} kg m^2", "",
             "| controller | J (rad) | ss mean abs e, joints 1-6 (rad) | ss max abs e, joints 1-6 (rad) | "
             "torque TV, sum (N m) | peak abs tau (N m) |", "|---|---|---|---|---|---|"]
    for key, m in metrics.items():
        lines.append(f"| {label(key)} | {float(m.objective):.3g} | "
                     + " ".join(f"{x:.2g}" for x in m.steady_mean_error) + " | "
                     + " ".join(f"{x:.2g}" for x in m.steady_max_error) + " | "
                     + f"{np.sum(m.torque_variation):.3g} | {np.max(m.peak_torque):.3g} |")
    for name in ("gftsm", "rbf_fntsm", "alssa_rbftsm"):
        lines.append(f"| paper {label(name)} | – | " + " ".join(f"{x:.2g}" for x in PAPER_TABLE3[name])
                     + " | " + " ".join(f"{x:.2g}" for x in PAPER_TABLE4[name]) + " | – | – |")
    print("\n".join(lines))
    path = write_record("accuracy" + (f"-{args.tag}" if args.tag else ""), {"env": environment(), "config": args.config, "overrides": args.set,
                                     "rows": record})
    print(f"wrote {shown(path)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
