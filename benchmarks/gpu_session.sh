#!/usr/bin/env bash
# One device-tool call that measures everything the GPU record needs (see benchmarks/README.md):
#   run(command="bash benchmarks/gpu_session.sh", carry=[".whl"], timeout_s=600)
# Stages are time-boxed so the call ends inside its 10-minute limit; everything lands in
# $OUT/gpu_session.tgz (benchmarks/results/*.json, runs/paper-gpu/, logs).
set -u
START=$(date +%s)
SAVE=${OUT:-/tmp/out}; unset OUT
save() { tar czf "$SAVE/gpu_session.tgz" benchmarks/results runs/paper-gpu runs_gpu.log 2>/dev/null; }
# Stage deadlines are seconds from the start for a 420 s call; BUDGET=N scales them to an N s call.
BUDGET=${BUDGET:-420}
left() { local t=$(( ${1} * BUDGET / 420 - ($(date +%s) - START) )); echo $(( t > 5 ? t : 5 )); }
source benchmarks/device_setup.sh || exit 1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee runs_gpu.log
mkdir -p runs
# 1. rollout throughput: fused chain backend (f32/f64, unroll 1/8) and MJX as the baseline
timeout $(left 85) python3 benchmarks/rollouts.py --horizon 1.0 --batches 30,65536 \
  --precision float32,float64 --unroll 1,8 --backends chain --tag gpu-chain 2>&1 | tail -14 | tee -a runs_gpu.log
save
timeout $(left 100) python3 benchmarks/rollouts.py --horizon 1.0 --batches 30 --precision float32 \
  --unroll 1 --backends mjx --tag gpu-mjx 2>&1 | tail -4 | tee -a runs_gpu.log
save
# 1b. XLA GPU flags: while loops and conditionals inside CUDA command buffers (no host sync per step)
XLA_FLAGS="--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL" timeout $(left 125) python3 benchmarks/rollouts.py \
  --horizon 1.0 --batches 30 --precision float32,float64 --unroll 1,8 --backends chain --tag gpu-cmdbuf-chain 2>&1 | tail -6 | tee -a runs_gpu.log
save
VARIANT=$(python3 benchmarks/pick_variant.py)
echo "variant: $VARIANT" | tee -a runs_gpu.log
save
# 2. the paper's protocol through the CLI (tables, figures, result.json)
timeout $(left 330) python3 -m alssa_jax.cli --config configs/paper.toml --out runs/paper-gpu --force --quiet $VARIANT 2>&1 | tail -12 | tee -a runs_gpu.log
save
# 3. K = 1 vs K = 32 independent searches in one batch (50 iterations each: the ratio is the point)
timeout $(left 375) python3 benchmarks/protocol.py --runs 1,32 --quiet $VARIANT --set search.iterations=20 2>&1 | tail -4 | tee -a runs_gpu.log
save
# 4. the C-loop peers on this host's CPU, against the project on the GPU (same call, same machine)
timeout $(left 405) python3 benchmarks/peers.py --horizon 1.0 --backends chain,mjx --precisions float64 2>&1 | tail -7 | tee -a runs_gpu.log
save
# 5. the sharded code path on this one GPU (issue 5: multi-GPU kinds are withheld)
timeout $(left 415) python3 benchmarks/scaling.py --devices 1,2 --runs 32 --iterations 20 $VARIANT 2>&1 | tail -5 | tee -a runs_gpu.log
save
save
echo "total $(( $(date +%s) - START )) s"
