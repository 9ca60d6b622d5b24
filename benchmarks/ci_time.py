"""What CI costs: `.ci/run` (README's install, the smoke run, README's test command) in a fresh
clone of the committed code, timed, on this machine.

    python benchmarks/ci_time.py [--cache cold|warm] [--tag NAME]

cold: alssa_jax's compile cache (ALSSA_JAX_CACHE) is a new empty folder, as on a fresh CI machine;
warm: the user's cache (~/.cache/alssa_jax) as it is. pip's own download cache is what the machine
has in both. The clone is of HEAD (uncommitted changes are not measured); ../shared is copied
beside it where it exists (tests read the paper's data from there).
Writes benchmarks/results/ci-<tag>-<platform>.json (default tag: the cache mode).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

from _common import environment, table, write_record

ROOT = Path(__file__).resolve().parent.parent


def _git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True,
                          check=True).stdout.strip()


def run_ci(cache: str) -> dict:
    """One `.ci/run` in a fresh clone; returns its times and pytest's counts."""
    with tempfile.TemporaryDirectory(prefix="alssa-ci-") as work:
        work = Path(work)
        subprocess.run(["git", "clone", "-q", str(ROOT), str(work / "main")], check=True)
        shared = ROOT.parent / "shared"
        if shared.is_dir():
            shutil.copytree(shared, work / "shared", symlinks=True)
        env = {**os.environ, "CI": "true"}
        env.pop("ALSSA_JAX_CACHE", None)
        if cache == "cold":
            env["ALSSA_JAX_CACHE"] = str(work / "cache")
        t0 = time.perf_counter()
        proc = subprocess.run(["bash", ".ci/run"], cwd=work / "main", env=env,
                              capture_output=True, text=True)
        wall = time.perf_counter() - t0
    tail = (proc.stdout + proc.stderr)[-3000:]
    if proc.returncode != 0:
        raise SystemExit(f".ci/run failed ({proc.returncode}):\n{tail}")
    summary = re.search(r"(\d+) passed(?:, (\d+) skipped)?.* in ([\d.]+)s", proc.stdout)
    if summary is None:
        raise SystemExit(f"no pytest summary in .ci/run's output:\n{tail}")
    passed, skipped, suite_s = int(summary[1]), int(summary[2] or 0), float(summary[3])
    return {"cache": cache, "ci_wall_s": wall, "suite_s": suite_s,
            "install_and_smoke_s": wall - suite_s, "passed": passed, "skipped": skipped}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", choices=("cold", "warm"), default="cold")
    ap.add_argument("--tag", default=None)
    args = ap.parse_args(argv)
    row = run_ci(args.cache)
    env = environment()
    record = {"env": env, "commit": _git("rev-parse", "--short", "HEAD"), "rows": [row]}
    print(table([row], list(row)))
    path = write_record(f"ci-{args.tag or args.cache}", record)
    print(f"wrote benchmarks/results/{path.name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
