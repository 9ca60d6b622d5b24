#!/usr/bin/env bash
# The GPU record when little device time is left (about 4 minutes of command):
#   run(command="bash benchmarks/gpu_quick.sh", carry=[".whl"], timeout_s=210)
# chain-backend rollouts (float64, unroll 1/8, batch 30 and 65536), the paper protocol through
# alssa-tune with the faster variant, K = 1 vs 32. $OUT/gpu_session.tgz is refreshed per stage.
set -u
START=$(date +%s)
SAVE=${OUT:-/tmp/out}; unset OUT
save() { tar czf "$SAVE/gpu_session.tgz" benchmarks/results runs/paper-gpu runs_gpu.log 2>/dev/null; }
left() { local t=$(( ${1} - ($(date +%s) - START) )); echo $(( t > 5 ? t : 5 )); }
source benchmarks/device_setup.sh || exit 1
mkdir -p runs; nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee runs_gpu.log
timeout $(left 40) python3 benchmarks/rollouts.py --horizon 1.0 --batches 30,65536 --precision float64 \
  --unroll 1,8 --backends chain --tag gpu-chain 2>&1 | tail -6 | tee -a runs_gpu.log
save
VARIANT=$(python3 benchmarks/pick_variant.py)
echo "variant: $VARIANT" | tee -a runs_gpu.log
timeout $(left 150) python3 -m alssa_jax.cli --config configs/paper.toml --out runs/paper-gpu --force --quiet $VARIANT 2>&1 | tail -12 | tee -a runs_gpu.log
save
timeout $(left 195) python3 benchmarks/protocol.py --runs 1,32 --quiet $VARIANT --set search.iterations=20 2>&1 | tail -4 | tee -a runs_gpu.log
save
echo "total $(( $(date +%s) - START )) s"
