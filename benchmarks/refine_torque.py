"""Gradient refinement on the torque-limited tuning problem, from the swarm's best (issue 12).

    python benchmarks/refine_torque.py [--record benchmarks/results/optimisers-cpu.json]
        [--starts cma_es,de] [--eps 0,0.01] [--penalty 0,1] [--steps 50] [--lr 0.05]
        [--fd-eps 0,0.01,0.1] [--set k=v ...] [--out DIR] [--name refine-torque]

The problem is `optimisers.py`'s tuning_torque_limited (configs/optimisers.toml, commanded peak
|tau| <= max_torque on every joint, gains in [0.1, upper] searched in log space); the starting
gains are each listed optimiser's best of its 30 seeds from that record. Refinement runs on the
differentiable scan executor with the mjx backend in float64 (the chain backend's gradient
compiles ~5x slower on a CPU). For every (surrogate eps, hinge penalty) pair and start: J before
and after (the real objective; >= 1e20 would be infeasible), the peak torque, the steps, the
seconds (compile + run, and run alone for a start that reuses the compile). Also, at each start,
the gradient of J with the raw sgn and with the tanh(x/eps) surrogate against central finite
differences in log gains (steps 1e-4 and 1e-2; cosine similarity). Writes
<name>-<platform>.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import alssa_jax  # noqa: F401  (sets the CPU flags before JAX starts)
import numpy as np

from alssa_jax.config import load_config
from alssa_jax.objective import INFEASIBLE
from alssa_jax.refine import gradient, refine_gains
from alssa_jax.rollout import get_engine

from _common import RESULTS, environment, shown, write_record  # noqa: E402

CONTROLLER = "alssa_rbftsm"


def _floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",") if v]


def fd_gradient(engine, gains, rel: float) -> np.ndarray:
    """Central differences of J in log gains: dJ/dlog g_i with steps g exp(+-rel)."""
    d = gains.size
    up = gains[None] * np.exp(rel * np.eye(d))
    down = gains[None] * np.exp(-rel * np.eye(d))
    j = np.asarray(engine.evaluate(CONTROLLER, np.concatenate([up, down])).objective)
    return (j[:d] - j[d:]) / (2 * rel)


def cosine(a, b) -> float:
    a, b = np.asarray(a), np.asarray(b)
    n = np.linalg.norm(a) * np.linalg.norm(b)
    return float(a @ b / n) if n > 0 else float("nan")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--record", default=str(RESULTS / "optimisers-cpu.json"))
    ap.add_argument("--config", default="configs/optimisers.toml")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--starts", default="cma_es,de")
    ap.add_argument("--eps", default="0,0.01", help="surrogate eps of the refinement (0: raw)")
    ap.add_argument("--penalty", default="0,1", help="hinge weights (0: the 1e20 step)")
    ap.add_argument("--fd-eps", default="0,0.01,0.1", help="eps of the gradient comparison")
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--lr", type=float, default=0.05)
    ap.add_argument("--out", help="directory for the JSON record")
    ap.add_argument("--name", default="refine-torque", help="record name: <name>-<platform>.json")
    args = ap.parse_args(argv)
    rec = json.loads(Path(args.record).read_text())["tuning_torque_limited"]
    base = load_config(args.config, ["sim.backend=mjx", "sim.executor=scan", "sim.precision=float64",
                                     *args.set])
    cfg = base.replace(
        objective=dataclasses.replace(base.objective, max_torque=tuple(rec["max_torque"])),
        search=dataclasses.replace(base.search, upper=tuple(rec["upper"]), log_space=rec["log_space"]))
    assert cfg.sim.horizon == rec["horizon"], (cfg.sim.horizon, rec["horizon"])
    engine = get_engine(cfg)
    engine.activate()
    limit = float(np.max(rec["max_torque"]))
    starts = [s for s in args.starts.split(",") if s]
    out = {"env": environment(), "record": Path(args.record).name, "controller": CONTROLLER,
           "horizon": cfg.sim.horizon, "max_torque": limit, "upper": list(cfg.search.upper),
           "log_space": cfg.search.log_space, "steps": args.steps, "learning_rate": args.lr,
           "sim": {"backend": cfg.sim.backend, "executor": cfg.sim.executor,
                   "precision": cfg.sim.precision},
           "starts": {}, "refinements": [], "gradients": []}
    for name in starts:
        g0 = np.asarray(rec["best"][name]["gains"])
        m = engine.evaluate(CONTROLLER, g0[None])
        out["starts"][name] = {"gains": g0.tolist(), "search_objective": rec["best"][name]["objective"],
                               "objective": float(np.asarray(m.objective)[0]),
                               "peak_torque": float(np.max(np.asarray(m.peak_torque)))}
        fd = {rel: fd_gradient(engine, g0, rel) for rel in (1e-4, 1e-2)}
        for eps in _floats(args.fd_eps):
            t0 = time.perf_counter()
            grad = gradient(engine, CONTROLLER, g0, surrogate_eps=eps) * g0     # dJ/dlog g
            row = {"start": name, "surrogate_eps": eps, "dJ_dlog_gains": grad.tolist(),
                   "seconds": time.perf_counter() - t0,
                   **{f"cosine_fd_{rel:g}": cosine(grad, fd[rel]) for rel in fd}}
            out["gradients"].append(row)
            print(f"gradient {name:<7} eps {eps:<5g} cos(FD 1e-4) {row['cosine_fd_0.0001']:+.3f} "
                  f"cos(FD 1e-2) {row['cosine_fd_0.01']:+.3f}  {row['seconds']:.1f} s", flush=True)
        out["starts"][name]["fd_dJ_dlog_gains"] = {f"{rel:g}": fd[rel].tolist() for rel in fd}
    for eps in _floats(args.eps):
        for pen in _floats(args.penalty):
            for name in starts:
                g0 = np.asarray(rec["best"][name]["gains"])
                r = refine_gains(engine, CONTROLLER, g0, steps=args.steps, learning_rate=args.lr,
                                 surrogate_eps=eps, penalty=pen)
                m = engine.evaluate(CONTROLLER, r.gains_after[None])
                hist = r.history
                row = {"start": name, "surrogate_eps": eps, "penalty": pen,
                       "objective_before": r.objective_before, "objective_after": r.objective_after,
                       "relative_change": r.objective_after / r.objective_before - 1.0,
                       "feasible_after": bool(r.objective_after < INFEASIBLE),
                       "peak_torque_after": float(np.max(np.asarray(m.peak_torque))),
                       "infeasible_iterates": int(np.sum(hist[1:] >= INFEASIBLE)),
                       "best_step": int(np.argmin(hist)), "seconds": r.seconds,
                       "gains_after": r.gains_after.tolist(), "history": hist.tolist()}
                out["refinements"].append(row)
                print(f"refine {name:<7} eps {eps:<5g} penalty {pen:<3g} J {r.objective_before:.6g} -> "
                      f"{r.objective_after:.6g} ({row['relative_change']:+.3%}), peak "
                      f"{row['peak_torque_after']:.4f} N m, {row['infeasible_iterates']} infeasible "
                      f"iterates, best at step {row['best_step']}, {r.seconds:.1f} s", flush=True)
    path = write_record(args.name, out, args.out)
    print(f"wrote {shown(path)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
