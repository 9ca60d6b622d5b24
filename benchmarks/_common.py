"""Shared helpers for the benchmark scripts: environment record, JSON output, tables."""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def environment() -> dict:
    import jax
    import mujoco

    from alssa_jax._platform import cpu_name

    dev = jax.devices()[0]
    return {
        "device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
        "num_devices": jax.device_count(),
        "host": platform.node(),
        "cpu_count": os.cpu_count(),
        "host_cpu": cpu_name(),
        "python": sys.version.split()[0],
        "jax": jax.__version__,
        "mujoco": mujoco.__version__,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }


def config_or_exit(ap, path, overrides):
    """load_config(path, overrides), or one line naming the bad input and exit 2 (no traceback)."""
    from alssa_jax.config import ConfigError, load_config

    try:
        return load_config(path, overrides)
    except ConfigError as exc:
        ap.exit(2, f"{ap.prog}: {exc}\n")


def shown(path) -> str:
    """path as printed: relative to the working directory when below it (logs that are committed
    as records must hold no absolute paths)."""
    path = Path(path)
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return path.name


def write_record(name: str, record: dict, out_dir: str | None = None) -> Path:
    """Write record as JSON to benchmarks/results/<name>-<device>.json (and $OUT if set)."""
    dev = record["env"]["device"].split(":")[0]
    targets = [Path(out_dir) if out_dir else RESULTS]
    if os.environ.get("OUT"):
        targets.append(Path(os.environ["OUT"]))
    path = None
    for d in targets:
        d.mkdir(parents=True, exist_ok=True)
        path = d / f"{name}-{dev}.json"
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(record, indent=2, default=float))
        tmp.replace(path)
    return path


def table(rows: list[dict], cols: list[str]) -> str:
    """A markdown table of rows (dicts) with the given columns."""
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(r.get(c, "")) for c in cols) + " |" for r in rows]
    return "\n".join(lines)


def compile_metrics(engine, controller: str, gains):
    """The engine's batched metrics rollout compiled for `gains` (B, D) and the config's scenario.

    Returns (compiled, gains pytree, scenarios, compile seconds); call it and read the results
    inside `with engine.precision(), engine.placement():` (the caller's block), as tracing was.
    """
    import jax
    import numpy as np

    batch = np.shape(gains)[0]
    fn = engine._jit("metrics", controller)
    scen = jax.tree_util.tree_map(lambda x: np.broadcast_to(np.asarray(x), (batch, *np.shape(x))),
                                  engine.scenario())
    g = engine.gains(controller, gains)
    t0 = time.perf_counter()
    compiled = fn.lower(g, scen).compile()
    return compiled, g, scen, time.perf_counter() - t0
