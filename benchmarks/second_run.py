"""First against second run of the same config: what a second `alssa-tune` reuses.

    python benchmarks/second_run.py [--configs smoke,paper] [--paper-horizon 0.5] [--scan smoke]

Each config runs twice as a fresh process (`python -m alssa_jax.cli`), both with one new, empty
cache root (ALSSA_JAX_CACHE in a temporary directory): run 1 is cold (native C compiled, JAX's
persistent cache empty), run 2 reuses what run 1 stored. Wall = process start to exit (the files
are written just before). The search/evaluation split comes from each run's result.json.
`--scan CONFIGS` adds, for those configs, the chain scan path (sim.executor = scan: what a host without a C compiler gets,
float32 search) whose float64 evaluation trajectories JAX's persistent cache can store.
`--baseline REV` runs the code of git revision REV too (a temporary worktree, the same venv), each
config right before this code's, so that both meet the same machine (the CPU's speed drifts by
10-15 % over hours on a shared host).
Writes benchmarks/results/second-run-<platform>.json (with --baseline: second-run-ab-<platform>.json;
--tag NAME: NAME-<platform>.json). `--repeat N` adds N warm runs per config and code, the codes
alternating, and prints each code's median warm run.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import environment, shown, table, write_record

ROOT = Path(__file__).resolve().parent.parent


def python_path(code: Path) -> str:
    """PYTHONPATH with `code` first: its alssa_jax, then the caller's entries (the device tool's
    wheels folder, for one)."""
    return os.pathsep.join([str(code), *filter(None, os.environ.get("PYTHONPATH", "").split(os.pathsep))])


def one_run(config: Path, sets: list[str], cache: Path, out: Path, code: Path = ROOT) -> dict:
    env = {**os.environ, "ALSSA_JAX_CACHE": str(cache), "PYTHONPATH": python_path(code)}
    cmd = [sys.executable, "-m", "alssa_jax.cli", "--config", str(config), "--out", str(out),
           "--quiet", *(x for s in sets for x in ("--set", s))]
    t0 = time.perf_counter()
    # run from the output's folder: `python -m` puts the working directory first on sys.path,
    # which would shadow PYTHONPATH's code with a checkout there
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=out.parent)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}): {proc.stderr[-2000:]}")
    result = json.loads((out / "result.json").read_text())
    return {"process_wall_s": wall,
            "search_compile_s": sum(result["compile_seconds"].values()),
            "search_run_s": sum(result["run_seconds"].values()),
            "evaluation_s": result["evaluation_seconds"],
            "resolved": result["resolved"], "evaluation": result["evaluation"],
            "best_objective": result["best_objective"], "first_line": proc.stdout.splitlines()[1]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", default="smoke,paper")
    ap.add_argument("--paper-horizon", type=float, default=0.5, help="s (the paper's is 10)")
    ap.add_argument("--scan", default="", help="configs to run on the chain scan path too")
    ap.add_argument("--tag", default=None, help="record name (default second-run or second-run-ab)")
    ap.add_argument("--repeat", type=int, default=0, metavar="N",
                    help="N more warm runs per config and code after the first two, the codes "
                         "alternating (host drift then meets both alike); prints their medians")
    ap.add_argument("--baseline", default=None, metavar="REV",
                    help="also run the code of git revision REV (a temporary worktree), each config "
                         "right before this code's, so that both meet the same machine")
    args = ap.parse_args(argv)
    scan_configs = [c for c in args.scan.split(",") if c]
    with contextlib.ExitStack() as stack:
        codes = codes_to_time(stack, args.baseline)
        rows = _measure(args, scan_configs, codes)
    record = {"env": environment(), "paper_horizon_s": args.paper_horizon,
              "code": {k: rev for k, (_, rev) in codes.items()}, "repeat": args.repeat,
              "warm_median_s": _warm_medians(rows), "rows": rows}
    path = write_record(args.tag or ("second-run" + ("-ab" if args.baseline else "")), record)
    print(table(rows, ["config", "code", "path", "run", "backend", "executor", "precision",
                       "process_wall_s", "search_compile_s", "search_run_s", "evaluation_s"]))
    print(f"wrote {shown(path)}")
    return 0


def codes_to_time(stack: contextlib.ExitStack, baseline: str | None) -> dict:
    """{"baseline": (worktree of REV, short hash)} if baseline, then {"this": (ROOT, HEAD)}; the
    worktree lives as long as `stack`. Each code's runs import that code (checked)."""
    codes = {"this": (ROOT, _head())}
    if baseline:
        codes = {"baseline": stack.enter_context(_worktree(baseline)), **codes}
    for where, _ in codes.values():
        _check_imports(where)
    return codes


def _head() -> str:
    """HEAD's short hash; $GIT_COMMIT where there is no git checkout (the device tool's copy)."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                              text=True).stdout.strip()
    except OSError:
        head = ""
    return head or os.environ.get("GIT_COMMIT", "unknown")


@contextlib.contextmanager
def _worktree(rev: str):
    """(path, short hash) of a temporary git worktree of rev, removed afterwards."""
    short = subprocess.run(["git", "rev-parse", "--short", rev], cwd=ROOT, capture_output=True,
                           text=True)
    if short.returncode != 0:
        raise SystemExit(f"second_run.py: --baseline {rev}: not a git revision here")
    with tempfile.TemporaryDirectory(prefix="alssa-baseline-") as tmp:
        path = Path(tmp) / "code"
        subprocess.run(["git", "worktree", "add", "-q", "--detach", str(path), rev], cwd=ROOT,
                       check=True)
        try:
            yield path, short.stdout.strip()
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(path)], cwd=ROOT)


def _check_imports(code: Path) -> None:
    """one_run's environment (PYTHONPATH = code, run from another folder) imports code's alssa_jax."""
    with tempfile.TemporaryDirectory() as tmp:
        imported = subprocess.run([sys.executable, "-c", "import alssa_jax; print(alssa_jax.__file__)"],
                                  env={**os.environ, "PYTHONPATH": python_path(code)}, capture_output=True,
                                  text=True, cwd=tmp).stdout.strip()
    if Path(imported).resolve().parent.parent != code.resolve():
        raise SystemExit(f"second_run.py: the runs would import {imported}, not the code in {code}")


def _warm_runs(rows: list[dict]) -> dict[str, list[float]]:
    """{"config path code": the process walls of runs 2, 3, ... (the warm runs), sorted}."""
    groups: dict[str, list[float]] = {}
    for r in rows:
        if r["run"] >= 2:
            groups.setdefault(f"{r['config']} {r['path']} {r['code']}", []).append(r["process_wall_s"])
    return {k: sorted(v) for k, v in groups.items()}


def _warm_medians(rows: list[dict]) -> dict:
    """{"config path code": median process wall of the warm runs}."""
    return {k: statistics.median(v) for k, v in _warm_runs(rows).items()}


def _agree(name: str, path: str, runs: list[dict]) -> None:
    first = runs[0]
    for later in runs[1:]:
        if first["best_objective"] != later["best_objective"]:
            raise SystemExit(f"{name} {path}: a later run found J = {later['best_objective']!r}, "
                             f"run 1 {first['best_objective']!r}")


def _rows(name: str, path: str, overrides: list[str], code: str, rev: str, runs: list[dict],
          first_run: int) -> list[dict]:
    return [{"config": name, "code": code, "revision": rev, "overrides": overrides, "path": path,
             "run": k, "backend": r["resolved"]["backend"], "executor": r["resolved"]["executor"],
             "precision": r["resolved"]["precision"], **{key: r[key] for key in (
                 "process_wall_s", "search_compile_s", "search_run_s", "evaluation_s",
                 "best_objective", "evaluation", "first_line")}}
            for k, r in enumerate(runs, first_run)]


def _measure(args, scan_configs: list[str], codes: dict) -> list[dict]:
    rows = []
    for name in args.configs.split(","):
        sets = [f"sim.horizon={args.paper_horizon}"] if name == "paper" else []
        paths = {"auto": []} | ({"scan": ["sim.executor=scan"]} if name in scan_configs else {})
        for path, extra in paths.items():
            with tempfile.TemporaryDirectory() as tmp:
                config = ROOT / "configs" / f"{name}.toml"
                runs = {}
                for code, (where, _) in codes.items():
                    cache = Path(tmp) / f"cache-{code}"
                    runs[code] = [one_run(config, sets + extra, cache, Path(tmp) / f"out-{code}{k}", where)
                                  for k in (1, 2)]
                    _agree(name, path, runs[code])
                    rows.extend(_rows(name, path, sets + extra, code, codes[code][1], runs[code], 1))
                    rows[-1]["second_vs_first"] = runs[code][1]["process_wall_s"] / runs[code][0]["process_wall_s"]
                    print(table(rows[-2:], ["config", "code", "path", "run", "process_wall_s",
                                            "search_compile_s", "search_run_s", "evaluation_s"]), flush=True)
                for k in range(3, 3 + args.repeat):        # more warm runs, the codes alternating
                    for code, (where, _) in codes.items():
                        more = one_run(config, sets + extra, Path(tmp) / f"cache-{code}",
                                       Path(tmp) / f"out-{code}{k}", where)
                        _agree(name, path, [runs[code][0], more])
                        rows.extend(_rows(name, path, sets + extra, code, codes[code][1], [more], k))
                if args.repeat:
                    warm = _warm_runs(rows)
                    for code in codes:
                        runs_s = warm[f"{name} {path} {code}"]
                        print(f"{name} {path} {code}: warm runs {', '.join(f'{w:.2f}' for w in runs_s)} s, "
                              f"median {statistics.median(runs_s):.2f} s", flush=True)
    return rows


if __name__ == "__main__":
    raise SystemExit(main())
