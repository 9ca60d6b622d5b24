"""Memory and compile time of the refinement's gradient against the horizon, by mode.

    python benchmarks/refine_memory.py [--steps 300,1000,3000,10000] [--modes forward,reverse]
        [--checkpoints none,step,nested] [--controller alssa_rbftsm] [--set k=v ...] [--run]
        [--refiner S] [--tag NAME] [--out DIR]

For each horizon (K steps of sim.dt) it compiles dJ/dgains at the config's gains
(`refine.compiled_gradient`) in forward mode (D tangents, no tape) and in reverse mode with each
checkpoint mode ("none": plain reverse mode through the scan; "step": the scan body in
jax.checkpoint; "nested": round(sqrt(K))-step blocks, blocks and steps checkpointed;
`closed_loop.scan_steps`), and records XLA's compiled.memory_analysis() (temporaries, arguments,
output; `refine.gradient_memory`) and the compile seconds; --run also times one call of that
compiled gradient; --refiner S also compiles the whole S-step refiner (`refine.make_refiner`,
the compiled program alssa-tune runs) and records its trace + compile seconds. Writes <tag>-<platform>.json (default tag refine-memory) to DIR (default
benchmarks/results).
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import alssa_jax  # noqa: F401  (sets the CPU flags before JAX starts)
import jax
import jax.numpy as jnp
import numpy as np

from alssa_jax.config import from_overrides
from alssa_jax.controllers import default_gains
from alssa_jax.objective import search_bounds
from alssa_jax.refine import compiled_gradient, gradient_memory, make_refiner
from alssa_jax.registry import CHECKPOINTS, REFINE_MODES
from alssa_jax.rollout import get_engine

from _common import config_or_exit, environment, shown, write_record  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", help="TOML config (default: the built-in defaults)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--steps", default="300,1000,3000,10000")
    ap.add_argument("--modes", default="forward,reverse")
    ap.add_argument("--checkpoints", default="none,step,nested", help="reverse mode's")
    ap.add_argument("--controller", default="alssa_rbftsm")
    ap.add_argument("--run", action="store_true", help="also time one gradient evaluation")
    ap.add_argument("--refiner", type=int, default=0, metavar="S",
                    help="also compile the S-step refiner (0: no)")
    ap.add_argument("--tag", default="refine-memory", help="the record's name")
    ap.add_argument("--out", help="directory for the JSON record")
    args = ap.parse_args(argv)
    base = config_or_exit(ap, args.config, args.set) if args.config else from_overrides({}, args.set)
    modes = [m for m in args.modes.split(",") if m]
    checkpoints = [c for c in args.checkpoints.split(",") if c]
    for flag, given, allowed in (("--modes", modes, REFINE_MODES), ("--checkpoints", checkpoints, CHECKPOINTS)):
        for v in given:
            if v not in allowed:
                ap.error(f"{flag}: allowed {', '.join(allowed)}; got {v!r}")
    if args.refiner < 0:
        ap.error(f"--refiner: must be >= 0, got {args.refiner}")
    variants = [(m, c) for m in modes for c in (checkpoints if m == "reverse" else ["none"])]
    rows = []
    for k in (int(s) for s in args.steps.split(",") if s):
        cfg = base.replace(sim=dataclasses.replace(base.sim, horizon=k * base.sim.dt))
        engine = get_engine(cfg)
        engine.activate()
        g = jnp.asarray(list(default_gains(args.controller, engine.cfg).values()), engine.dtype)
        lo, hi = search_bounds(engine, args.controller, None, None)
        for mode, checkpoint in variants:
            t0 = time.perf_counter()
            compiled = compiled_gradient(engine, args.controller, g, checkpoint=checkpoint, mode=mode)
            mem = gradient_memory(engine, args.controller, g, compiled=compiled)
            row = {"steps": engine.task.num_steps, "mode": mode, "checkpoint": checkpoint, **mem,
                   "temp_bytes_per_step": mem.get("temp_size_in_bytes", 0) / engine.task.num_steps,
                   "compile_s": time.perf_counter() - t0}
            if args.run:
                jax.block_until_ready(compiled(g))
                t0 = time.perf_counter()
                grad = jax.block_until_ready(compiled(g))[0]
                row.update(run_s=time.perf_counter() - t0, gradient=np.asarray(grad).tolist())
            if args.refiner:
                t0 = time.perf_counter()
                make_refiner(engine, args.controller, args.refiner, 0.05, checkpoint=checkpoint,
                             mode=mode).lower(g, lo, hi).compile()
                row.update(refiner_steps=args.refiner, refiner_compile_s=time.perf_counter() - t0)
            rows.append(row)
            print(f"K = {row['steps']:>6}  {mode:<7} {checkpoint:<7} temp {row.get('temp_size_in_bytes', 0) / 1e6:10.3f} MB"
                  f"  ({row['temp_bytes_per_step']:9.1f} B/step)  compile {row['compile_s']:6.1f} s"
                  + (f"  run {row['run_s']:.3f} s" if "run_s" in row else "")
                  + (f"  refiner compile {row['refiner_compile_s']:.1f} s" if args.refiner else ""), flush=True)
    sim = engine.cfg.sim
    record = {"env": environment(), "controller": args.controller,
              "sim": {"backend": sim.backend, "executor_of_gradient": "scan", "precision": sim.precision,
                      "dt": sim.dt, "unroll": sim.unroll},
              "gains": dict(zip(engine.controllers[args.controller].gain_names, map(float, g))),
              "note": "XLA's compiled.memory_analysis() of dJ/dgains (jax.jacfwd in forward mode, "
                      "jax.grad in reverse), one gain vector; temp = XLA temporaries (the stored "
                      "residuals live there); compile_s = trace + compile (cold only with an empty "
                      "ALSSA_JAX_CACHE)",
              "rows": rows}
    path = write_record(args.tag, record, args.out)
    print(f"wrote {shown(path)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
