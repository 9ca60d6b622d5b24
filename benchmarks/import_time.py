"""What importing costs every run: `import ml_dtypes`, `import jax` and `import alssa_jax.cli`'s
run-time imports, each in fresh processes, for the installed packages and for other ml_dtypes
builds unpacked elsewhere.

    python benchmarks/import_time.py [--repeats 5] [--ml-dtypes DIR ...]

--ml-dtypes DIR: a folder holding another ml_dtypes package (an unpacked wheel: `unzip
ml_dtypes-0.7.0-*.whl -d DIR`), put first on PYTHONPATH for its rows. The median of the repeats is
reported; every process imports numpy first, so the rows time the module alone.
Writes benchmarks/results/import-time-<platform>.json.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

from _common import environment, table, write_record

MODULES = ("ml_dtypes", "jax", "matplotlib.figure")
_PROBE = ("import json, time, numpy; t = time.perf_counter(); import {module}; "
          "dt = time.perf_counter() - t; import ml_dtypes; "
          "print(json.dumps({{'seconds': dt, 'ml_dtypes': ml_dtypes.__version__}}))")


def timed_import(module: str, pythonpath: str | None) -> dict:
    env = dict(os.environ)
    if pythonpath:
        env["PYTHONPATH"] = os.pathsep.join(p for p in (pythonpath, env.get("PYTHONPATH")) if p)
    done = subprocess.run([sys.executable, "-c", _PROBE.format(module=module)], env=env,
                          capture_output=True, text=True, cwd=Path(__file__).resolve().parent)
    if done.returncode != 0:
        raise SystemExit(f"import_time.py: importing {module} failed:\n{done.stderr[-1500:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--ml-dtypes", nargs="*", default=[], metavar="DIR")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.exit(2, f"{ap.prog}: --repeats: at least 1, got {args.repeats}\n")
    for d in args.ml_dtypes:
        if not (Path(d) / "ml_dtypes" / "__init__.py").is_file():
            ap.exit(2, f"{ap.prog}: --ml-dtypes {d}: holds no ml_dtypes package\n")
    rows = []
    for where in [None, *args.ml_dtypes]:
        for module in MODULES:
            takes = [timed_import(module, where) for _ in range(args.repeats)]
            rows.append({"module": module, "ml_dtypes": takes[0]["ml_dtypes"],
                         "source": "installed" if where is None else "--ml-dtypes",
                         "median_s": statistics.median(t["seconds"] for t in takes),
                         "min_s": min(t["seconds"] for t in takes),
                         "max_s": max(t["seconds"] for t in takes), "repeats": args.repeats})
            print(table(rows[-1:], ["module", "ml_dtypes", "source", "median_s", "min_s", "max_s"]),
                  flush=True)
    record = {"env": environment(), "rows": rows}
    path = write_record("import-time", record)
    print(table(rows, ["module", "ml_dtypes", "source", "median_s", "min_s", "max_s"]))
    print(f"wrote benchmarks/results/{path.name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
