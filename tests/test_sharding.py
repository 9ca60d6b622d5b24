"""The sharded search on 4 forced CPU devices equals the single-device search (issue 5),
for the scan rollout (SPMD partitioner) and the one-kernel rollout (shard_map); the multi-lane
kernel's sharded evaluation equals its single-device one."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

SCRIPT = r"""
import json, sys
import alssa_jax
import jax, numpy as np
from alssa_jax.config import Config, SearchConfig, SimConfig
from alssa_jax.rollout import get_engine
from alssa_jax.search import run_search
from alssa_jax.sharding import use_devices, make_mesh

assert jax.device_count() == 4, jax.devices()
engine = get_engine(Config(sim=SimConfig(horizon=0.05, backend="chain"), search=SearchConfig(population=5, iterations=3, runs=2)))
single = run_search(engine, optimizer="ssa", seed=4, quiet=True)
with use_devices(4) as mesh:
    sharded = run_search(engine, optimizer="ssa", seed=4, quiet=True, label="sharded")
    # the executable really is partitioned over the 4 devices
    exe = engine.cache[("search", "alssa_rbftsm", "ssa", 2, 5, 3, (0, 1, 2, 3))][0]
    text = exe.as_text()
# the one-kernel rollout goes through shard_map: same search on 1 and 4 devices
# (float64, as every test: with XLA:CPU's fast math a float32 interpreted kernel may round one
# ulp apart when the per-device program is fused differently)
fused = get_engine(Config(sim=SimConfig(horizon=0.05, backend="pallas", precision="float64"),
                          search=SearchConfig(population=5, iterations=3, runs=2)))
fused_single = run_search(fused, optimizer="ssa", seed=4, quiet=True)
with use_devices(4):
    fused_sharded = run_search(fused, optimizer="ssa", seed=4, quiet=True)
# the multi-lane kernel (rollouts are rows of its packed tiles): sharded evaluation
lanes = get_engine(Config(sim=SimConfig(horizon=0.05, backend="pallas", kernel_lanes=8,
                                         precision="float64")))
g = np.random.default_rng(0).uniform(0.5, 2.5, (21, 6))
lanes_single = np.asarray(lanes.evaluate("alssa_rbftsm", g).objective)
with use_devices(4):
    lanes_sharded = np.asarray(lanes.evaluate("alssa_rbftsm", g).objective)
print(json.dumps({
    "lanes_equal": float(np.max(np.abs(lanes_single - lanes_sharded))),
    "lanes_finite": int(np.isfinite(lanes_sharded).sum()),
    "fused_equal": float(np.max(np.abs(fused_single.history_best - fused_sharded.history_best))),
    "mesh": mesh.size,
    "gains_equal": float(np.max(np.abs(single.best_gains - sharded.best_gains))),
    "hist_equal": float(np.max(np.abs(single.history_best - sharded.history_best))),
    "partitioned": "num_partitions=4" in text or "sharding={devices=[4" in text,
}))
"""


def test_sharded_search_equals_single_device(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT),
           "XLA_FLAGS": os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"}
    proc = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env,
                          timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["mesh"] == 4
    assert out["partitioned"]
    assert out["gains_equal"] < 1e-12 and out["hist_equal"] < 1e-12
    assert out["fused_equal"] < 1e-12
    assert out["lanes_finite"] == 21 and out["lanes_equal"] < 1e-12
