"""Print the alssa-tune overrides of the fastest GPU variant at batch 30.

Reads benchmarks/results/rollouts-gpu-{pallas,chain}-*.json (rollouts.py --tag gpu-pallas /
gpu-chain). float64, the default, is kept when it is within 15 % of the fastest. Used by
gpu_session.sh.
"""

import glob
import json
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"

files = glob.glob(str(RESULTS / "rollouts-gpu-pallas-*.json")) + glob.glob(str(RESULTS / "rollouts-gpu-chain-*.json"))
rows = [r for f in files for r in json.load(open(f))["rows"]
        if r.get("batch") == 30 and "arm_steps_per_s" in r and r.get("finite", 1) > 0]
best = max(rows, key=lambda r: r["arm_steps_per_s"]) if rows else {"backend": "chain", "precision": "float64", "unroll": 1}
f64 = [r for r in rows if r["precision"] == "float64"]
if f64 and max(r["arm_steps_per_s"] for r in f64) > 0.85 * best["arm_steps_per_s"]:
    best = max(f64, key=lambda r: r["arm_steps_per_s"])
print(f"--set sim.backend={best['backend']} --set sim.precision={best['precision']} --set sim.unroll={best['unroll']}")
