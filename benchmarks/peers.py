"""Every way to run the closed loop, side by side: arm-steps/s and the ratio to the C peer.

    python benchmarks/peers.py [--horizon 1.0] [--batch 30] [--controller alssa_rbftsm]
        [--methods c,numpy,jax] [--threads 1,0] [--backends mjx,chain] [--executors scan,kernel]
        [--precisions float64,float32] [--check-rollouts 30] [--tag TAG]

Methods (same model, controller, gains and horizon; one arm-step = one arm advanced 1 ms):
  c-peer-<n>t        MuJoCo C + the controller in C (benchmarks/cpeer), OpenMP, n threads
                     (--threads: 0 = every core of this host), the lean step (only the MuJoCo
                     stages this plant needs); c-peer-mjstep-<n>t: the same with mj_step1/2
  numpy-serial       numpy controller + MuJoCo C, one rollout at a time (mj_step1 / mj_step2)
  numpy-lockstep     MjData stepped in lock-step, the controller vectorised over them
                     (alssa_jax/reference.py: the validated reference; the first
                     --check-rollouts of the batch)
  alssa_jax-<backend>-<executor>-<precision>
                     the metrics rollout, vmapped over `batch` (backend in registry.DYNAMICS,
                     executor in registry.EXECUTORS; "pallas" is chain + kernel; the kernel
                     executor has the chain dynamics only, so mjx x kernel is not run)
Every row carries max_rel_dJ against the numpy lock-step J (float64) and vs_c_peer, its rate over
the C peer's on all cores, measured in the same run, and arm_steps_per_cpu_s (per CPU second of
this process, all threads: on a shared machine it moves less with the load than the wall rate).
A method that fails here is recorded with its error, not fatal. Writes
benchmarks/results/peers[-TAG]-<platform>.json (device, cores and load average named) after every
row, and prints a table with the protocol time each rate implies (30 x 500 x 10 000 = 1.5e8
arm-steps).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import alssa_jax  # noqa: E402,F401  (XLA flags before JAX starts)
import jax  # noqa: E402
import numpy as np  # noqa: E402

from alssa_jax.config import Config, ConfigError, SimConfig  # noqa: E402
from alssa_jax.reference import reference_rollout  # noqa: E402
from alssa_jax.registry import CONTROLLER_GAINS, DYNAMICS, EXECUTORS, PRECISIONS  # noqa: E402
from alssa_jax.rollout import Engine  # noqa: E402

from _common import compile_metrics, environment, shown, table, write_record  # noqa: E402

PROTOCOL_ARM_STEPS = 30 * 500 * 10_000
METHOD_GROUPS = ("c", "numpy", "jax")
COLUMNS = ["method", "threads", "batch", "arm_steps_per_s", "vs_c_peer", "arm_steps_per_cpu_s", "protocol_min",
           "compile_s", "max_rel_dJ", "error"]


def _names(allowed):
    """An argparse type: a comma list, each name in `allowed` (argparse exits 2 naming the option)."""
    def parse(text: str) -> list[str]:
        names = [x.strip() for x in text.split(",") if x.strip()]
        if not names or any(x not in allowed for x in names):
            raise argparse.ArgumentTypeError(f"allowed {', '.join(allowed)} (comma-separated); got {text!r}")
        return names
    return parse


def _timed(fn, repeats: int) -> tuple[float, float]:
    """(wall s, CPU s of this process, all its threads) of the median of `repeats` calls of fn()."""
    times = []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        times.append((time.perf_counter() - t0, time.process_time() - c0))
    return sorted(times)[len(times) // 2]


def _rel(j, j_ref) -> float:
    j, j_ref = np.asarray(j, float), np.asarray(j_ref, float)
    return float(np.max(np.abs(j - j_ref) / np.abs(j_ref)))


def measure_c_peer(cfg: Config, controller: str, gains, threads: int, repeats: int, *,
                   lean: bool = True) -> tuple[dict, np.ndarray]:
    from cpeer import CPeer

    peer = CPeer(cfg, controller, lean=lean)
    n = threads or peer.max_threads
    peer.rollouts(gains, threads=n)                    # warm: pages, caches, OpenMP pool
    holder = {}
    run_s, cpu_s = _timed(lambda: holder.setdefault("m", peer.rollouts(gains, threads=n)), repeats)
    name = f"c-peer-{n}t" if lean else f"c-peer-mjstep-{n}t"
    return {"method": name, "threads": n, "lean": lean, "run_s": run_s, "cpu_s": cpu_s}, holder["m"].objective


def measure_jax(cfg: Config, controller: str, gains, repeats: int) -> tuple[dict, np.ndarray]:
    engine = Engine(cfg)
    # trace, compile and run in the engine's precision (scoped x64), on its device (native: the CPU)
    with engine.precision(), engine.placement():
        compiled, g, scen, compile_s = compile_metrics(engine, controller, gains)
        out = jax.block_until_ready(compiled(g, scen))   # warm-up
        run_s, cpu_s = _timed(lambda: jax.block_until_ready(compiled(g, scen)), repeats)
    return {"compile_s": compile_s, "run_s": run_s, "cpu_s": cpu_s}, np.asarray(out.objective)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizon", type=float, default=1.0, help="s (default 1.0)")
    ap.add_argument("--batch", type=int, default=30)
    ap.add_argument("--controller", choices=list(CONTROLLER_GAINS), default="alssa_rbftsm")
    ap.add_argument("--methods", type=_names(METHOD_GROUPS), default=list(METHOD_GROUPS))
    ap.add_argument("--threads", default="1,0", help="C peer thread counts (0 = every core)")
    ap.add_argument("--serial-rollouts", type=int, default=3)
    ap.add_argument("--check-rollouts", type=int, default=30,
                    help="the numpy lock-step reference (and its row) runs the first N rollouts; every "
                         "method's J is checked on those")
    ap.add_argument("--backends", type=_names((*DYNAMICS, "pallas")), default=["mjx", "chain"])
    ap.add_argument("--executors", type=_names(tuple(EXECUTORS)), default=list(EXECUTORS),
                    help="off a GPU the kernel executor runs in Pallas' interpreter")
    ap.add_argument("--precisions", type=_names(PRECISIONS), default=list(PRECISIONS))
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per method (median)")
    ap.add_argument("--tag", default="", help="record name peers-TAG-<platform>.json")
    ap.add_argument("--out-dir", default=None, help="where the record goes (default benchmarks/results)")
    args = ap.parse_args(argv)
    try:
        threads = [int(x) for x in args.threads.split(",") if x.strip()]
    except ValueError:
        ap.error(f"--threads: expected comma-separated integers >= 0, got {args.threads!r}")
    if any(t < 0 for t in threads):
        ap.error(f"--threads: expected integers >= 0 (0 = every core), got {args.threads!r}")
    for name in ("batch", "serial_rollouts", "check_rollouts", "repeats"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')}: must be >= 1, got {getattr(args, name)}")
    try:
        cfg = Config(sim=SimConfig(horizon=args.horizon))   # validated on construction
    except ConfigError as exc:
        ap.error(f"--horizon: {exc}")

    steps = cfg.sim.num_steps
    rng = np.random.default_rng(0)
    gains = rng.uniform(0.5, 2.5, size=(args.batch, len(CONTROLLER_GAINS[args.controller])))
    load_start = os.getloadavg()
    rows: list[dict] = []
    extra: dict = {}

    def add(row: dict, batch: int, j=None) -> None:
        if "run_s" in row:
            row["batch"] = batch
            row["arm_steps_per_s"] = batch * steps / row["run_s"]
            row["arm_steps_per_cpu_s"] = batch * steps / row["cpu_s"]   # what a shared machine moves least
            row["protocol_min"] = PROTOCOL_ARM_STEPS / row["arm_steps_per_s"] / 60
            if row["method"].startswith("c-peer"):
                row["thread_us_per_arm_step"] = 1e6 * row["run_s"] * row["threads"] / (batch * steps)
            if j is not None:
                n = min(len(j), len(j_ref))      # the rollouts the reference ran
                row["max_rel_dJ"] = _rel(np.asarray(j)[:n], j_ref[:n])
        rows.append(row)
        print({k: row[k] for k in COLUMNS if k in row}, flush=True)
        save()

    def save():   # after every row, so a time-boxed run keeps what it measured
        c_rows = [r for r in rows if r["method"].startswith("c-peer") and "run_s" in r]
        base = max(c_rows, key=lambda r: (r["threads"], r["arm_steps_per_s"]), default=None)
        for r in rows:
            if base and "arm_steps_per_s" in r:
                r["vs_c_peer"] = r["arm_steps_per_s"] / base["arm_steps_per_s"]
        record = {"env": {**environment(), "load_avg_start": load_start,
                          "load_avg_end": os.getloadavg()},
                  "horizon_s": args.horizon, "controller": args.controller, "batch": args.batch,
                  "c_peer_baseline": base["method"] if base else None, **extra, "rows": rows}
        return write_record("peers" + (f"-{args.tag}" if args.tag else ""), record, args.out_dir)

    # the reference J (and the numpy rows) first: every other row is checked against it
    checked = min(args.check_rollouts, args.batch)
    t0, c0 = time.perf_counter(), time.process_time()
    _, lock = reference_rollout(cfg, args.controller, gains[:checked], batch=checked, record=False)
    lock_s, lock_cpu_s = time.perf_counter() - t0, time.process_time() - c0
    j_ref = np.array([m.objective for m in lock])

    most = max(threads, key=lambda n: n or 1 << 30)   # 0 = every core
    base_name = None
    if "c" in args.methods:   # the lean step at each thread count, then mj_step1/2 on the most
        for n, lean in [(n, True) for n in threads] + [(most, False)]:
            try:
                row, j = measure_c_peer(cfg, args.controller, gains, n, args.repeats, lean=lean)
                if lean and n == most:
                    base_name = row["method"]
            except Exception as exc:  # no compiler, a build error: a finding, not a stop
                add({"method": f"c-peer{'' if lean else '-mjstep'}-{n}t", "threads": n,
                     "error": f"{type(exc).__name__}: {str(exc)[:300]}"}, args.batch)
                continue
            add(row, args.batch, j)
    if "numpy" in args.methods:
        serial = min(args.serial_rollouts, args.batch)
        t0, c0 = time.perf_counter(), time.process_time()
        j_serial = [reference_rollout(cfg, args.controller, gains[i], record=False)[1][0].objective
                    for i in range(serial)]
        add({"method": "numpy-serial", "threads": 1, "run_s": time.perf_counter() - t0,
             "cpu_s": time.process_time() - c0}, serial, j_serial)
        add({"method": "numpy-lockstep", "threads": 1, "run_s": lock_s, "cpu_s": lock_cpu_s}, checked, j_ref)
    if "jax" in args.methods:
        seen = set()
        for backend in args.backends:
            for executor in args.executors:
                if executor == "kernel" and backend == "mjx":   # the kernel has the chain dynamics only
                    continue
                for prec in args.precisions:
                    sim = SimConfig(horizon=args.horizon, backend=backend, executor=executor, precision=prec)
                    name = f"alssa_jax-{sim.backend}-{sim.executor}-{prec}"   # "pallas" -> chain, kernel
                    if name in seen:
                        continue
                    seen.add(name)
                    try:
                        row, j = measure_jax(dataclasses.replace(cfg, sim=sim), args.controller, gains, args.repeats)
                    except Exception as exc:  # a backend that cannot build here is a finding, not a stop
                        add({"method": name, "error": f"{type(exc).__name__}: {str(exc)[:300]}"}, args.batch)
                        continue
                    add({"method": name, **row}, args.batch, j)
    start = next((r for r in rows if r["method"] == base_name), None)
    if start is not None:   # the baseline again at the end: how far the load moved meanwhile
        again, _ = measure_c_peer(cfg, args.controller, gains, most, args.repeats)
        extra["c_peer_rate_end_over_start"] = start["run_s"] / again["run_s"]
    path = save()
    print(table(rows, COLUMNS))
    drift = extra.get("c_peer_rate_end_over_start")
    print(f"load average {load_start[0]:.2f} at the start, {os.getloadavg()[0]:.2f} at the end "
          f"({os.cpu_count()} cores)" + (f"; C peer rate at the end / at the start {drift:.3f}" if drift else "")
          + f"; wrote {shown(path)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
