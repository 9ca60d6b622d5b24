"""How fast Ctrl-C ends alssa-tune: SIGINT at a series of times into a run, the seconds from the
signal to the process's exit, the exit code and what was left behind.

    python benchmarks/interrupt.py [--config configs/smoke.toml] [--times 0.2,0.6,...] [--cache cold]

Each time is one fresh `python -m alssa_jax.cli` process (the installed command's entry point,
`cli.console`), sent SIGINT that many seconds after it started. --cache cold gives every process a
new empty compile cache (each run compiles its C and XLA code, so the signal lands in a compile);
warm (default) shares one cache that a first, uninterrupted run fills. A row is bad when the exit
code is not 130, or anything is left in the output's parent folder (the partial folder, DIR) or a
C build folder in the cache (a half-built native rollout).
Writes benchmarks/results/interrupt-<tag>-<platform>.json.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import environment, shown, table, write_record

ROOT = Path(__file__).resolve().parent.parent
TIMES = "0.2,0.6,1.0,1.5,2.0,2.5,3.0,3.5,4.0,4.5,5.0,5.5,6.0,6.5"


def one(config: Path, after: float, cache: Path, work: Path) -> dict:
    """SIGINT `after` seconds into one run; the seconds to exit and what was left."""
    out = work / "out"
    env = {**os.environ, "ALSSA_JAX_CACHE": str(cache), "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "alssa_jax.cli", "--config", str(config),
                             "--out", str(out), "--quiet"], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    time.sleep(after)
    t0 = time.perf_counter()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate()
    seconds = time.perf_counter() - t0
    left = sorted(p.name for p in work.iterdir())
    left += sorted(f"cache: {p.name}" for p in (cache / "native").glob(".build-*"))   # half-built C
    last = err.strip().splitlines()[-1] if err.strip() else ""
    return {"signal_at_s": after, "exit_after_s": seconds, "exit_code": proc.returncode,
            "left_behind": left, "message": last,
            "ok": proc.returncode == 130 and not left}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "configs" / "smoke.toml"))
    ap.add_argument("--times", default=TIMES, help="seconds after the start (comma-separated)")
    ap.add_argument("--cache", choices=("warm", "cold"), default="warm")
    ap.add_argument("--tag", default=None)
    args = ap.parse_args(argv)
    try:
        times = [float(t) for t in args.times.split(",")]
    except ValueError:
        ap.exit(2, f"{ap.prog}: --times: expected comma-separated seconds, got {args.times!r}\n")
    config = Path(args.config)
    if not config.is_file():
        ap.exit(2, f"{ap.prog}: --config {config}: no such file\n")
    rows = []
    with tempfile.TemporaryDirectory(prefix="alssa-interrupt-") as tmp:
        tmp = Path(tmp)
        shared = tmp / "cache"
        if args.cache == "warm":         # one uninterrupted run fills the shared cache
            subprocess.run([sys.executable, "-m", "alssa_jax.cli", "--config", str(config),
                            "--out", str(tmp / "warmup"), "--quiet"], check=True,
                           env={**os.environ, "ALSSA_JAX_CACHE": str(shared), "PYTHONPATH": str(ROOT)},
                           capture_output=True)
        for i, after in enumerate(times):
            work = tmp / f"work{i}"
            work.mkdir()
            cache = shared if args.cache == "warm" else tmp / f"cache{i}"
            rows.append(one(config, after, cache, work))
            r = rows[-1]
            print(f"SIGINT at {after:4.1f} s: exit {r['exit_code']} after {r['exit_after_s']:.2f} s"
                  f"{'' if r['ok'] else '  BAD, left ' + str(r['left_behind'])}  ({r['message']})",
                  flush=True)
    cols = ["signal_at_s", "exit_after_s", "exit_code", "ok"]
    print(table(rows, cols))
    worst = max(r["exit_after_s"] for r in rows)
    print(f"slowest exit {worst:.2f} s; {sum(not r['ok'] for r in rows)} bad rows")
    record = {"env": environment(), "config": shown(config), "cache": args.cache,
              "slowest_exit_s": worst, "rows": rows}
    path = write_record(f"interrupt-{args.tag or args.cache}", record)
    print(f"wrote benchmarks/results/{path.name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
