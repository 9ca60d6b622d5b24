"""Robustness of fixed gains across scenarios, in one vmapped call per controller.

    python benchmarks/robustness.py [--config configs/paper.toml] [--gains alpha,beta,k1,k2,k3,k4]
        [--set section.key=value ...]

The grid: nominal-model scale (M0 = s M) x disturbance amplitude (tau_d = A sin t). Every cell is a
`Scenario` of the same batch, so each controller is one `evaluate` call. Prints J (rad) per cell
for GFTSM and RBF-FNTSM at their config gains and ALSSA-RBFTSM at the given (tuned) gains.
Writes benchmarks/results/robustness-<platform>.json.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import alssa_jax as aj  # noqa: E402
import numpy as np  # noqa: E402

from alssa_jax.controllers import default_gains  # noqa: E402
from alssa_jax.report import label  # noqa: E402

from _common import config_or_exit, environment, shown, write_record  # noqa: E402

SCALES = (0.6, 0.8, 1.0, 1.2)
AMPLITUDES = (0.0, 0.5, 1.0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(Path(__file__).resolve().parent.parent / "configs" / "paper.toml"))
    ap.add_argument("--gains", default="2.7,1.8,0.1,0.8,1.4,1.5", help="ALSSA-RBFTSM gains (default: the paper's)")
    ap.add_argument("--set", action="append", default=[])
    args = ap.parse_args(argv)
    cfg = config_or_exit(ap, args.config, args.set)
    engine = aj.get_engine(cfg)
    grid = [(s, a) for s in SCALES for a in AMPLITUDES]
    base = engine.scenario()
    n = len(grid)
    scen = aj.Scenario(np.broadcast_to(np.asarray(base.initial_position), (n, 6)),
                       np.broadcast_to(np.asarray(base.initial_velocity), (n, 6)),
                       np.array([a for _, a in grid]), np.array([s for s, _ in grid]))
    tuned = [float(x) for x in args.gains.split(",")]
    rows = {}
    for name, gains in (("gftsm", None), ("rbf_fntsm", None), ("alssa_rbftsm", tuned)):
        vec = gains if gains is not None else list(default_gains(name, cfg).values())
        m = engine.evaluate(name, np.tile(vec, (n, 1)), scen)
        rows[name] = np.asarray(m.objective).reshape(len(SCALES), len(AMPLITUDES))
    head = "| controller | model scale | " + " | ".join(f"A = {a:g} N m" for a in AMPLITUDES) + " |"
    lines = [f"J (rad) over {cfg.sim.horizon:g} s; ALSSA-RBFTSM gains {tuned}", "", head,
             "|---|---|" + "---|" * len(AMPLITUDES)]
    for name, table in rows.items():
        for i, s in enumerate(SCALES):
            lines.append(f"| {label(name)} | {s:g} | " + " | ".join(f"{x:.3g}" for x in table[i]) + " |")
    print("\n".join(lines))
    path = write_record("robustness", {"env": environment(), "config": args.config, "overrides": args.set,
                                       "scales": SCALES, "amplitudes": AMPLITUDES, "tuned_gains": tuned,
                                       "objective": {k: v.tolist() for k, v in rows.items()}})
    print(f"wrote {shown(path)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
