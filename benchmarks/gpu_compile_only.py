"""Compile the GPU's rollout programs for an H100 on this host, without a GPU: a preflight and compile times.

    pip install "jax[cuda12]==<this jax's version>"     # the CUDA compiler (no GPU needed)
    python benchmarks/gpu_compile_only.py [--target h100] [--batches 30,65536]
        [--programs kernel,scan-chain,scan-mjx,search] [--precision float32,float64]
        [--kernel-lanes 1,8] [--config configs/paper.toml] [--set section.key=value ...] [--tag TAG]

Builds each program the GPU session times (benchmarks/gpu_session.sh: the one-kernel rollout per
sim.kernel_lanes, the chain and MJX scans, for the paper's controller over a 1 s horizon; and
"search": the whole compiled search of --config as alssa-tune builds it on a GPU, sim.* = "auto"
resolved for a GPU, one row per optimiser of search.optimizers and --kernel-lanes value, its
batch the rollouts of an iteration), traced for a GPU (alssa_jax._platform.building_for) and
compiled by this host's XLA:GPU for the target (benchmarks/_gpu_target.py). The search is built
with its two host calls (the progress line and the Ctrl-C flag) as the FFI calls of
`alssa_jax.host_ffi` into its CUDA handlers, registered without their check (it needs a GPU;
row "host_calls": "ffi"); where the bridge cannot be built, without them ("none"): a compile-only
build cannot lower a Python host callback (JAX needs a GPU client for it, jax-ml/jax#23971).
Per program: lower and compile seconds on this host, and
from ptxas the kernels, the most registers a thread and the spill bytes; for the rollout kernel
(XLA's own Triton build) its registers, spills and, with a cuobjdump (pip install triton), the
SASS instructions of its time-step loop. A program that fails to build is a row with its error: the point of a preflight is
to find that here rather than in a GPU call. Nothing runs, so there is no GPU timing; the compile
seconds are this host's CPU's (the GPU machine's are its own). Writes
benchmarks/results/gpu-compile-only[-TAG]-<target>-compile-only.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import _gpu_target  # noqa: E402

if not any(a in ("-h", "--help") for a in sys.argv[1:]):
    _gpu_target.use_compile_only_platform()   # before JAX starts
import alssa_jax  # noqa: E402,F401  (XLA flags before JAX starts)
import jax  # noqa: E402
import numpy as np  # noqa: E402

from alssa_jax import auto, host_ffi, search  # noqa: E402
from alssa_jax._platform import building_for  # noqa: E402
from alssa_jax.config import Config, ConfigError, SimConfig  # noqa: E402
from alssa_jax.rollout import Engine  # noqa: E402

from _common import config_or_exit, environment, shown, table, write_record  # noqa: E402

PROGRAMS = {"kernel": ("chain", "kernel"), "scan-chain": ("chain", "scan"), "scan-mjx": ("mjx", "scan"),
            "search": None}
CONTROLLER = "alssa_rbftsm"


def _traced_rollout(program, precision, lanes, batch, horizon):
    """A metrics rollout of `batch`: (engine, jitted fn, args, row); trace it for the GPU."""
    backend, executor = PROGRAMS[program]
    cfg = Config(sim=SimConfig(horizon=horizon, backend=backend, executor=executor, precision=precision,
                               kernel_lanes=lanes))
    engine = Engine(cfg)
    gains = engine.gains(CONTROLLER, np.ones((batch, len(engine.controllers[CONTROLLER].gain_names))))
    scen = jax.tree_util.tree_map(lambda x: np.broadcast_to(np.asarray(x), (batch, *np.shape(x))),
                                  engine.scenario())
    row = {"program": program, "precision": precision,
           "kernel_lanes": lanes if executor == "kernel" else None, "batch": batch}
    return engine, jax.jit(engine.metrics_fn(CONTROLLER)), (gains, scen), row


def _traced_search(cfg: Config, lanes: int, optimizer: str):
    """The config's search with `optimizer` as alssa-tune compiles it on a GPU, less its host
    callbacks."""
    cfg = cfg.replace(sim=dataclasses.replace(cfg.sim, kernel_lanes=lanes))
    cfg, resolution = auto.resolve(cfg)
    engine = Engine(cfg)
    controller = cfg.search.controller
    # the progress line and Ctrl-C flag as FFI calls into the bridge's CUDA handlers, as
    # alssa-tune builds them on a GPU (without a C compiler: the search without them)
    host_calls = host_ffi.assume_cuda_for_compile_only()
    relay = search._Relay() if host_calls else None
    fn = search.make_search(engine, controller, optimizer, relay, cfg.search.progress_every,
                            stop=relay)
    limits = search.run_limits(cfg, cfg.search.runs)
    total = cfg.search.runs if limits is None else limits.shape[0]
    with engine.precision():
        keys = jax.vmap(jax.random.PRNGKey)(np.arange(total))
        bound = np.zeros(len(engine.controllers[controller].gain_names), engine.dtype)
        args = (keys, None if limits is None else limits.astype(engine.dtype), bound, bound,
                search.strategy_params(cfg, optimizer))
    scenarios = cfg.scenarios.count if cfg.scenarios.count > 0 else 1
    row = {"program": "search", "precision": cfg.sim.precision, "kernel_lanes": cfg.sim.kernel_lanes,
           "batch": cfg.search.population * total * scenarios, "resolved": resolution.line(),
           "iterations": cfg.search.iterations, "optimizer": optimizer,
           "host_calls": "ffi" if host_calls else "none"}
    return engine, fn, args, row


def build(program: str, precision: str, lanes: int, batch: int, device, horizon: float,
          search_cfg: Config | None = None, optimizer: str | None = None) -> dict:
    """One program traced for a GPU and compiled for `device`: its record row."""
    with building_for("gpu"):
        if program == "search":
            engine, fn, args, row = _traced_search(search_cfg, lanes, optimizer)
        else:
            engine, fn, args, row = _traced_rollout(program, precision, lanes, batch, horizon)
        with engine.precision():
            built = _gpu_target.compile_for(fn.trace(*_gpu_target.on_device(args, device)))
    row.update(lower_s=built["lower_s"], compile_s=built["compile_s"],
               **_gpu_target.kernel_summary(built["kernels"]))
    text = built["compiled"].as_text()
    row["triton_calls"] = text.count('custom_call_target="__gpu$xla.gpu.triton"')
    if program == "search":    # the host calls compiled in (host_ffi's flag and report targets)
        row["ffi_calls"] = sum(text.count(f'custom_call_target="{t}"')
                               for t in (host_ffi.FLAG_TARGET, host_ffi.REPORT_TARGET))
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--target", default="h100", help="h100 or a GpuTargetConfigProto .txtpb")
    ap.add_argument("--batches", default="30,65536")
    ap.add_argument("--programs", default=",".join(PROGRAMS))
    ap.add_argument("--precision", default="float32,float64")
    ap.add_argument("--kernel-lanes", default="1,8", help="sim.kernel_lanes values for the kernel program")
    ap.add_argument("--horizon", type=float, default=1.0, help="s (the rollout programs)")
    ap.add_argument("--config", default="configs/paper.toml", help="the search program's config")
    ap.add_argument("--set", action="append", default=[], metavar="section.key=value",
                    help="override a key of --config (as alssa-tune --set)")
    ap.add_argument("--tag", default="")
    args = ap.parse_args(argv)
    split = lambda s: [x.strip() for x in s.split(",") if x.strip()]   # noqa: E731
    programs, precisions = split(args.programs), split(args.precision)
    for p in programs:
        if p not in PROGRAMS:
            ap.error(f"--programs: {p!r} is not one of {', '.join(PROGRAMS)}")
    try:
        batches = [int(b) for b in split(args.batches)]
        lanes_list = [int(k) for k in split(args.kernel_lanes)]
        for precision in precisions:
            for lanes in lanes_list:
                SimConfig(precision=precision, kernel_lanes=lanes, horizon=args.horizon)
    except ValueError as exc:
        ap.error(f"--batches / --kernel-lanes: integers, comma-separated ({exc})")
    except ConfigError as exc:
        ap.error(str(exc))
    if any(b < 1 for b in batches):
        ap.error("--batches: each must be >= 1")
    search_cfg = config_or_exit(ap, args.config, args.set) if "search" in programs else None
    try:
        device = _gpu_target.target_device(args.target)
    except _gpu_target.TargetError as exc:
        ap.exit(2, f"{ap.prog}: {exc}\n")
    env = environment()
    target = args.target if args.target in _gpu_target.TARGETS else os.path.splitext(os.path.basename(args.target))[0]
    env.update(device=f"{target}-compile-only:{device.device_kind}", compiled_on=env["device"],
               load_avg=os.getloadavg())
    name = "gpu-compile-only" + (f"-{args.tag}" if args.tag else "")
    rows = []
    optimizers = (search_cfg.search.optimizers or (search_cfg.search.optimizer,)) if search_cfg else ()
    jobs = [(program, precision, lanes, batch, None)
            for program in programs if program != "search" for precision in precisions
            for lanes in (lanes_list if program == "kernel" else [1]) for batch in batches]
    jobs += [("search", "auto", lanes, 0, name) for name in (optimizers if "search" in programs else ())
             for lanes in lanes_list]
    for program, precision, lanes, batch, optimizer in jobs:
        t0 = time.perf_counter()
        try:
            row = build(program, precision, lanes, batch, device, args.horizon, search_cfg,
                        optimizer)
        except Exception as exc:   # a program that does not build is the finding
            row = {"program": program, "precision": precision, "kernel_lanes": lanes,
                   "batch": batch, "optimizer": optimizer, "error": f"{type(exc).__name__}: {str(exc)[:300]}"}
        row["wall_s"] = time.perf_counter() - t0
        rows.append(row)
        print({k: (round(v, 2) if isinstance(v, float) else v) for k, v in row.items() if k != "loop_opcodes"},
              flush=True)
        path = write_record(name, {"env": env, "controller": CONTROLLER,
                                   "horizon_s": args.horizon, "rows": rows})
    print(table(rows, ["program", "optimizer", "precision", "kernel_lanes", "batch", "lower_s", "compile_s",
                       "ptx_kernels", "max_registers", "spill_store_bytes", "rollout_spill_store_bytes",
                       "loop_instructions", "loop_local_memory_ops", "error"]))
    print(f"wrote {shown(path)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
