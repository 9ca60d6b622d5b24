#!/usr/bin/env bash
# After `run(command="bash benchmarks/gpu_session.sh", ...)`: bash benchmarks/gpu_ingest.sh FILES_AT
# Unpacks gpu_session.tgz, copies the JSON records into benchmarks/results/, each CLI run's tables,
# result, config, history and figures into benchmarks/results/<run>/ (paper-gpu = the cold run,
# paper-gpu-2 = the second run, paper-gpu-cuda = it with CUDA started, paper-gpu-kernel(-2) = the
# same on the kernel, paper-gpu-lanes8, robust-gpu), the log into benchmarks/results/gpu-session.log,
# and prints the log. APPEND=1 (after a second call with STAGES=...) appends the log instead.
set -eu
cd "$(dirname "$0")/.."
tmp=$(mktemp -d)
tar xzf "$1/gpu_session.tgz" -C "$tmp"
cp "$tmp"/benchmarks/results/*-gpu.json "$tmp"/benchmarks/results/*-gpu.png benchmarks/results/ 2>/dev/null || true
for pair in paper-gpu-1:paper-gpu paper-gpu-2:paper-gpu-2 paper-gpu-cuda:paper-gpu-cuda \
    paper-gpu-kernel-1:paper-gpu-kernel \
    paper-gpu-kernel-2:paper-gpu-kernel-2 paper-gpu-lanes8:paper-gpu-lanes8 robust-gpu:robust-gpu; do
  src=${pair%%:*}; dst=${pair##*:}
  [ -d "$tmp/runs/$src" ] || continue
  rm -rf "benchmarks/results/$dst" && mkdir -p "benchmarks/results/$dst"
  for f in tables.md result.json config.toml history.csv torques.png position_error.png convergence.png; do
    [ -f "$tmp/runs/$src/$f" ] && cp "$tmp/runs/$src/$f" "benchmarks/results/$dst/"
  done
  # the config's relative model path was written for runs/<run>/, one folder less deep than here
  [ -f "benchmarks/results/$dst/config.toml" ] && \
    sed -i 's|^model = "\.\./\.\./assets/|model = "../../../assets/|' "benchmarks/results/$dst/config.toml"
done
if [ -f "$tmp/runs_gpu.log" ]; then
  if [ "${APPEND:-0}" = 1 ]; then cat "$tmp/runs_gpu.log" >> benchmarks/results/gpu-session.log
  else cp "$tmp/runs_gpu.log" benchmarks/results/gpu-session.log; fi
fi
cat "$tmp/runs_gpu.log"
ls benchmarks/results/*-gpu.json benchmarks/results/paper-gpu* benchmarks/results/robust-gpu 2>/dev/null || true
