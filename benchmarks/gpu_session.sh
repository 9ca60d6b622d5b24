#!/usr/bin/env bash
# One device-tool call that measures everything the GPU record needs (see benchmarks/README.md):
#   run(command="bash benchmarks/gpu_session.sh", carry=[".whl"], timeout_s=570)
# Stages run in the order of the open goals they answer, each time-boxed so the call ends inside
# its limit; everything lands in $OUT/gpu_session.tgz after each stage (benchmarks/results/*.json,
# runs/paper-gpu-{1,2}/, runs/robust-gpu/, runs_gpu.log). BUDGET=N scales the deadlines to an N s call.
# STAGES="4 5 6" runs only those stages (1f 1 1l 1k 1t 2 3 3m 3u 3b 4 5 6 7 3c; default all, in that order): a second
# call on the warm machine takes what the first did not reach.
set -u
START=$(date +%s)
SAVE=${OUT:-/tmp/out}; unset OUT
save() { tar czf "$SAVE/gpu_session.tgz" benchmarks/results runs/paper-gpu-1 runs/paper-gpu-2 runs/paper-gpu-cuda runs/paper-gpu-kernel-1 runs/paper-gpu-kernel-2 runs/paper-gpu-lanes8 runs/robust-gpu runs_gpu.log 2>/dev/null; }
BUDGET=${BUDGET:-540}
# seconds left before the stage deadline D (seconds from the start of a 540 s call), at least 5
left() { local t=$(( ${1} * BUDGET / 540 - ($(date +%s) - START) )); echo $(( t > 5 ? t : 5 )); }
rem() { echo $(( BUDGET - ($(date +%s) - START) - 5 )); }
STAGES=${STAGES:-1f 1 1l 1k 1t 2 3 3m 3u 3b 4 5 6 7 3c}
want() { [[ " $STAGES " == *" $1 "* ]]; }
wall() { python3 -c "import time; print(round(time.time() - $1, 1))"; }
source benchmarks/device_setup.sh || exit 1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee runs_gpu.log
echo "host cores: $(nproc)  commit: ${GIT_COMMIT:-$(cat .git-commit 2>/dev/null || echo unknown)}  stages: $STAGES" | tee -a runs_gpu.log
mkdir -p runs
export ALSSA_JAX_CACHE=$PWD/runs/cache
# 1f. issue 13 item 4: whether GPU programs call the host through the FFI bridge's CUDA handlers
#     (then JAX's persistent cache can store the search: stage 1's second run compiles nothing), or
#     why they keep Python callbacks (host_ffi._check_cuda failed)
#     (a crash: the stages after it run with ALSSA_JAX_NO_FFI=1, as before the bridge); then the
#     native executor's programs on the host CPU device
if want 1f; then
timeout $(left 25) python3 -c "
import time
from alssa_jax import host_ffi, _platform
import jax; jax.devices()
with _platform.building_for('gpu'):
    t0 = time.perf_counter(); ok = host_ffi.available(); t1 = time.perf_counter()
    print('GPU host calls:', 'ffi' if ok else host_ffi.unavailable_reason())
    print(f'bridge build + CUDA check: {t1 - t0:.2f} s')
" > runs/ffi-check.log 2>&1; echo "exit $?" >> runs/ffi-check.log
tail -4 runs/ffi-check.log | tee -a runs_gpu.log
# a check that failed cleanly leaves the GPU programs on callbacks by itself (the CPU ones keep the bridge)
grep -q "^GPU host calls:" runs/ffi-check.log || { export ALSSA_JAX_NO_FFI=1; echo "ALSSA_JAX_NO_FFI=1 from here" | tee -a runs_gpu.log; }
# the native executor's programs (the float64 evaluation, a native search) run on the host's CPU
# device (Engine.placement): a short native engine here; if it fails, the stages after it keep them
# on the GPU (ALSSA_JAX_NATIVE_ON_DEFAULT_DEVICE=1, as before)
timeout $(left 55) python3 -c "
import time
t0 = time.perf_counter()
import numpy as np
import alssa_jax
from alssa_jax.config import load_config
cfg = load_config('configs/smoke.toml', overrides=['sim.backend=chain', 'sim.executor=native',
                                                  'sim.precision=float64', 'sim.horizon=0.05'])
engine = alssa_jax.get_engine(cfg)
m, tr = engine.evaluate('gftsm', np.ones((3, 4))), engine.trajectory('gftsm')
print('native engine on:', engine.platform, 'J', float(np.asarray(m.objective)[0]), 'steps', len(np.asarray(tr.e)))
print(f'native engine check (two C builds): {time.perf_counter() - t0:.2f} s')
" > runs/native-check.log 2>&1; echo "exit $?" >> runs/native-check.log
tail -3 runs/native-check.log | tee -a runs_gpu.log
grep -q "^native engine on: cpu" runs/native-check.log || { export ALSSA_JAX_NATIVE_ON_DEFAULT_DEVICE=1; echo "ALSSA_JAX_NATIVE_ON_DEFAULT_DEVICE=1 from here" | tee -a runs_gpu.log; }
# what starting JAX's GPU backend costs a process (a native search on the host does not need it):
# import + jax.devices(), with the GPU, with JAX_PLATFORMS=cpu (what alssa-tune's host-only runs do:
# the CUDA plugin is still imported and its libraries loaded, only its client is not made), and
# with the plugins not even discovered (JAX's private _plugins_registered: what skipping them could
# add), three times each
for i in 1 2 3; do
  for plat in default cpu cpu-noplugins; do
    t0=$(date +%s.%N)
    if [ $plat = cpu ]; then JAX_PLATFORMS=cpu timeout 60 python3 -c "import jax; jax.devices()" 2>/dev/null
    elif [ $plat = cpu-noplugins ]; then JAX_PLATFORMS=cpu timeout 60 python3 -c "import jax
from jax._src import xla_bridge as xb
xb._plugins_registered = True
jax.devices()" 2>/dev/null
    else timeout 60 python3 -c "import jax; jax.devices()" 2>/dev/null; fi
    echo "jax start ($plat backends) $i: $(wall $t0) s" | tee -a runs_gpu.log
  done
done
save
fi
# 1. issue 13: the paper's protocol through the CLI with NO overrides (sim.* = "auto": float32 search,
#    float64 evaluation; the search in native C on this host's cores if its 30 rollouts fit one
#    round of their vector lanes, else the kernel: auto.py), cold and then a second run (<= 20 s / <= 12 s)
if want 1; then
for run in 1 2; do
  t0=$(date +%s.%N)
  timeout $(left $(( run == 1 ? 120 : 165 ))) python3 -m alssa_jax.cli --config configs/paper.toml \
    --out runs/paper-gpu-$run --force --quiet 2>&1 | tail -14 | tee -a runs_gpu.log
  echo "paper.toml run $run: process wall $(wall $t0) s" | tee -a runs_gpu.log
  save
done
# the same second run with JAX's GPU backend started (JAX_PLATFORMS=cuda,cpu: what alssa-tune did
# before it left CUDA unstarted for a run whose every program is C on the host: auto.host_only)
t0=$(date +%s.%N)
JAX_PLATFORMS=cuda,cpu timeout $(left 190) python3 -m alssa_jax.cli --config configs/paper.toml \
  --out runs/paper-gpu-cuda --force --quiet 2>&1 | tail -3 | tee -a runs_gpu.log
echo "paper.toml JAX_PLATFORMS=cuda,cpu: process wall $(wall $t0) s" | tee -a runs_gpu.log
save
fi
# 1l. the native lanes on this host, side by side in whole runs: the paper's protocol (second runs,
#     each width built first) at 16 (AVX-512 only), 8 and 4 float32 lanes, alternated, twice each;
#     the search seconds go to benchmarks/results/paper-lanes-ab-gpu.json
if want 1l; then
widths="8 4"; grep -qw avx512f /proc/cpuinfo && widths="16 8 4"
for l in $widths; do ALSSA_JAX_NATIVE_LANES=$l timeout $(left 200) python3 -m alssa_jax.cli --config configs/paper.toml \
  --out runs/paper-lanes-$l --force --quiet --set search.iterations=2 > /dev/null 2>&1; done     # builds
for rep in 1 2; do for l in $widths; do
  ALSSA_JAX_NATIVE_LANES=$l timeout $(left 300) python3 -m alssa_jax.cli --config configs/paper.toml \
    --out runs/paper-lanes-$l-$rep --force --quiet > /dev/null 2>&1
  echo "paper.toml lanes $l run $rep: exit $?" | tee -a runs_gpu.log
done; done
python3 - "$widths" <<'PY' 2>&1 | tee -a runs_gpu.log
import json, sys, os
sys.path.insert(0, "benchmarks")
from _common import environment, write_record
rows = []
for rep in (1, 2):
    for lanes in sys.argv[1].split():
        path = f"runs/paper-lanes-{lanes}-{rep}/result.json"
        if os.path.exists(path):
            r = json.load(open(path))
            rows.append({"lanes": int(lanes), "run": rep, "search_s": r["run_seconds"]["alssa"],
                         "wall_s": r["wall_seconds"], "best_objective": r["best_objective"]})
            print(f"lanes {lanes} run {rep}: search {rows[-1]['search_s']:.2f} s, wall {rows[-1]['wall_s']:.2f} s")
write_record("paper-lanes-ab", {"env": environment(), "config": "configs/paper.toml", "rows": rows})
PY
save
fi
# 1k. issue 13: the same protocol with the search on the GPU (sim.executor = kernel), cold and a
#     second run: the other side of auto's choice at batch 30 (stage 1 may have picked native C),
#     and whether a second GPU run loads its search from the cache (result.json compile_seconds)
if want 1k; then
for run in 1 2; do
  t0=$(date +%s.%N)
  timeout $(left $(( run == 1 ? 255 : 310 ))) python3 -m alssa_jax.cli --config configs/paper.toml \
    --out runs/paper-gpu-kernel-$run --force --quiet --set sim.executor=kernel 2>&1 | tail -3 | tee -a runs_gpu.log
  echo "paper.toml executor=kernel run $run: process wall $(wall $t0) s" | tee -a runs_gpu.log
  save
done
fi
# 1t. issue 13: the Python part of building the GPU's search program (make_search + trace), which
#     no cache saves: 1.0 s traced on the 2-core AMD EPYC (trace-time-cpu.json), on this host's CPU?
if want 1t; then
timeout $(left 330) python3 benchmarks/trace_time.py --cases gpu:paper --repeat 3 2>&1 | tail -5 | tee -a runs_gpu.log
save
fi
# 2. issue 14: the robust protocol S = 64 x N = 30 x T = 500 x 10 s (9.6e9 arm-steps), goal <= 2 min
#    on one H100: the [sim] of robust-cpu.toml (native C) replaced by the kernel
if want 2; then
t0=$(date +%s.%N)
timeout $(left 420) python3 -m alssa_jax.cli --config configs/robust-cpu.toml --out runs/robust-gpu --force --quiet \
  --set sim.backend=chain --set sim.executor=kernel --set sim.precision=auto \
  --set scenarios.count=64 --set search.population=30 --set search.iterations=500 --set sim.horizon=10 \
  --set scenarios.heldout=false 2>&1 | tail -8 | tee -a runs_gpu.log
echo "robust protocol: process wall $(wall $t0) s" | tee -a runs_gpu.log
save
fi
# 3. issue 13: the one-kernel rollout's throughput per batch (goal >= 8e9 arm-steps/s at 65 536),
#    a rollout a thread (kernel_lanes = 1) and a joint a thread (kernel_lanes = 8, item 3)
if want 3; then
timeout $(left 480) python3 benchmarks/rollouts.py --horizon 1.0 --batches 30,960,65536 \
  --precision float32 --backends pallas --kernel-lanes 1,8 --tag gpu-pallas 2>&1 | tail -9 | tee -a runs_gpu.log
save
fi
# 3m. issue 13: stage 3's kernels with sim.kernel_math = "accurate" (libdevice's exp, log, tanh, sin,
#     cos and IEEE division, as before kernel_math.py), the baseline of stage 3's default "fast",
#     side by side on this machine; then the fast float32 kernel's J against the numpy loop (and
#     its speed against the C peer on every core) at batch 960
if want 3m; then
timeout $(left 490) python3 benchmarks/rollouts.py --horizon 1.0 --batches 30,65536 \
  --precision float32 --backends pallas --kernel-lanes 1,8 --kernel-math accurate --tag gpu-pallas-accurate 2>&1 | tail -6 | tee -a runs_gpu.log
save
timeout $(left 505) python3 benchmarks/peers.py --horizon 1.0 --batch 960 --methods c,jax \
  --backends chain --executors kernel --precisions float32 --threads 0 --tag cpeer-b960-kernel-fast 2>&1 | tail -4 | tee -a runs_gpu.log
save
fi
# 3u. the kernel at batch 65 536 with sim.unroll = 2 (two time steps a loop iteration, written out:
#     Pallas' Triton lowering has no scan unroll) against 1, side by side: whether steps overlap
#     (pip Triton for sm_90: 1 921 instructions a step against 1 908, its compile 7x as long)
if want 3u; then
timeout $(left 500) python3 benchmarks/rollouts.py --horizon 1.0 --batches 65536 \
  --precision float32 --backends pallas --kernel-lanes 1 --unroll 1,2 --tag gpu-pallas-unroll 2>&1 | tail -4 | tee -a runs_gpu.log
save
fi
# 3b. the paper's protocol with the multi-lane kernel (second run: the cache is warm for the rest)
if want 3b; then
t0=$(date +%s.%N)
timeout $(left 510) python3 -m alssa_jax.cli --config configs/paper.toml --out runs/paper-gpu-lanes8 --force --quiet \
  --set sim.executor=kernel --set sim.kernel_lanes=8 2>&1 | tail -3 | tee -a runs_gpu.log
echo "paper.toml kernel_lanes=8: process wall $(wall $t0) s" | tee -a runs_gpu.log
save
fi
# 4. issue 13: the C peer on this host's cores (1 thread and every core) beside the one-kernel
#    rollout and the native C rollout on the same cores, J checked against the numpy loop, batch 30
#    (the protocol's) and 960
if want 4; then
# (batch 30 over 5 s and 5 timed runs a method: the native C's calls of a few ms at 1 s are noisy)
# (the kernel at batch 30 in processes of its own, at 1 s and 5 s: on 2026-12-22 it stopped once with
# CUDA_ERROR_ILLEGAL_INSTRUCTION at 5 s in the same process as the rest, which then lost the device)
for b in 30 960; do
  if [ $b = 30 ]; then hz=(--horizon 5.0 --repeats 5); ex=native; else hz=(--horizon 1.0); ex=kernel,native; fi
  timeout $(left $(( b == 30 ? 515 : 530 ))) python3 benchmarks/peers.py "${hz[@]}" --batch $b --methods c,jax \
    --backends chain --executors $ex --precisions float32,float64 --threads 1,0 --tag cpeer-b$b 2>&1 | tail -7 | tee -a runs_gpu.log
  save
  if [ $b = 30 ]; then
    for h in 1 5; do   # (whether the fault follows the horizon)
      timeout $(left $(( h == 1 ? 520 : 525 ))) python3 benchmarks/peers.py --horizon $h.0 --batch 30 --methods c,jax \
        --backends chain --executors kernel --precisions float32 --threads 0 --tag cpeer-b30-kernel-h$h 2>&1 | tail -4 | tee -a runs_gpu.log
      save
    done
  fi
done
# the native C's round at narrower float32 lanes than the register's (libmvec's variant of each
# width; 0 = scalar C) at the paper's 30 rollouts and 120: on an AVX-512 host 16 lanes put the 30 in
# two groups over two cores, 8 in four over four, 4 in eight over eight; which round is shortest there
# (and float64 at its widths: the float64 evaluation's, and a float64 search's, lanes choice)
lanes_list="8 4 0"; grep -qw avx512f /proc/cpuinfo && lanes_list="16 8 4 0"
for lanes in $lanes_list; do
  ALSSA_JAX_NATIVE_LANES=$lanes timeout $(left 525) python3 benchmarks/rollouts.py --horizon 1.0 --batches 30,120 \
    --precision float32 --backends chain --executors native --tag native-lanes$lanes 2>&1 | grep "^| chain" | tee -a runs_gpu.log
  save
  l64=$(( lanes / 2 )); [ $lanes = 0 ] && l64=0
  ALSSA_JAX_NATIVE_LANES=$l64 timeout $(left 527) python3 benchmarks/rollouts.py --horizon 1.0 --batches 3,30,120 \
    --precision float64 --backends chain --executors native --tag native-f64-lanes$l64 2>&1 | grep "^| chain" | tee -a runs_gpu.log
  save
done
fi
# 5. issues 12/13: K = 1 vs K = 32 independent seeds in one batch (20 iterations: the ratio is the point)
if want 5; then
timeout $(left 535) python3 benchmarks/protocol.py --runs 1,32 --quiet --set search.iterations=20 \
  --set sim.executor=kernel 2>&1 | tail -4 | tee -a runs_gpu.log
save
fi
# 6. issue 12: every optimiser x 30 seeds as one batch against one seed (goal <= 2x on the GPU), the
#    paper's tuning problem at 1 s and T = 20 (without evosax on the device: the native optimisers)
#    (under 150 s left: four of them; the record is written at the end, so the timeout keeps a margin)
if want 6 && [ "$(rem)" -gt 75 ]; then
  if python3 -c "import evosax.algorithms" 2>/dev/null; then
    opts=(); [ "$(rem)" -lt 150 ] && opts=(--set 'search.optimizers=["alssa","ssa","cma_es","de"]')
  else
    opts=(--set 'search.optimizers=["alssa","ssa","alssa_corrected","random_search"]')
  fi
  r=$(rem); timeout $(( r - 20 )) python3 benchmarks/optimisers.py --skip-functions --problems paper \
    --set sim.horizon=1.0 --set search.iterations=20 --set sim.executor=kernel --seed-timing all ${opts[@]+"${opts[@]}"} 2>&1 \
    | grep -E "seeds vs 1 seed|^tuning:|wrote|Error|error" | tee -a runs_gpu.log
  save
fi
# 7. issue 13 item 6: the float32/float64 chain-scan step's HLO, kernels and their time
if want 7 && [ "$(rem)" -gt 40 ]; then
  # the concat and per-joint variants first (the float32 concatenate's warp divergence: benchmarks/README.md)
  r=$(rem); timeout $(( r < 80 ? r : 80 )) python3 benchmarks/hlo_probe.py --max-seconds 50 2>&1 | tail -9 | tee -a runs_gpu.log
  save
fi
if want 7 && [ "$(rem)" -gt 40 ]; then   # the same step with XLA's fusion pass off: no fusion, so no duplication
  r=$(rem); XLA_FLAGS="${XLA_FLAGS:-} --xla_disable_hlo_passes=priority-fusion" timeout $(( r < 45 ? r : 45 )) \
    python3 benchmarks/hlo_probe.py --variants float32-concat,float64-concat --tag nofusion --max-seconds 25 2>&1 | tail -5 | tee -a runs_gpu.log
  save
fi
# 3c. issue 13: the one-kernel rollout without LLVM's FMA contraction, the baseline of the
#     default GPU flag (_platform.GPU_FMA_FLAG, in stage 3 and stage 4's J checks; on one H100
#     it ran the float32 step 16-20 % faster): no alssa_jax XLA flags, on a compile cache of its
#     own (JAX's cache key holds no backend extra options, so a shared cache hands either run the
#     other's kernels: on 2026-12-22 a first try took stage 3's, compile 0.6 s, the same J)
if want 3c && [ "$(rem)" -gt 45 ]; then
  r=$(rem); ALSSA_JAX_NO_XLA_FLAGS=1 ALSSA_JAX_CACHE=$PWD/runs/cache-no-flags timeout $(( r - 5 )) \
    python3 benchmarks/rollouts.py --horizon 1.0 --batches 30,65536 --precision float32 --backends pallas \
    --kernel-lanes 1,8 --tag gpu-pallas-no-flags 2>&1 | tail -7 | tee -a runs_gpu.log
  save
fi
echo "total $(( $(date +%s) - START )) s" | tee -a runs_gpu.log
save
