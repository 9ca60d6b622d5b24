#!/usr/bin/env bash
# After `run(command="bash benchmarks/gpu_session.sh", ...)`: bash benchmarks/gpu_ingest.sh FILES_AT
# Unpacks gpu_session.tgz, copies the JSON records into benchmarks/results/ and the paper run's
# tables, result, config and three figures into benchmarks/results/paper-gpu/, prints the log.
set -eu
cd "$(dirname "$0")/.."
tmp=$(mktemp -d)
tar xzf "$1/gpu_session.tgz" -C "$tmp"
cp "$tmp"/benchmarks/results/*-gpu.json benchmarks/results/ 2>/dev/null || true
if [ -d "$tmp/runs/paper-gpu" ]; then
  rm -rf benchmarks/results/paper-gpu && mkdir -p benchmarks/results/paper-gpu
  for f in tables.md result.json config.toml history.csv torques.png position_error.png convergence.png; do
    [ -f "$tmp/runs/paper-gpu/$f" ] && cp "$tmp/runs/paper-gpu/$f" benchmarks/results/paper-gpu/
  done
fi
cat "$tmp/runs_gpu.log"
ls benchmarks/results/*-gpu.json benchmarks/results/paper-gpu 2>/dev/null
