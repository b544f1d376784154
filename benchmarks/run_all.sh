#!/usr/bin/env bash
# Runs every kernel benchmark on one device and keeps each log.
#   bash benchmarks/run_all.sh cuda:0 logs/        (or cpu)
# Each benchmark prints this project beside its anchor, with the device name; a failing one
# is reported and the others still run.
set -uo pipefail
device=${1:-cpu}
logs=${2:-benchmark_logs}
mkdir -p "$logs"
here=$(cd "$(dirname "$0")" && pwd)
status=0
for bench in bench_tsdf bench_sparse_conv bench_sparse_ops bench_postprocess bench_synth bench_metrics; do
  [ -f "$here/$bench.py" ] || continue
  echo "=== $bench --device $device"
  if ! python3 "$here/$bench.py" --device "$device" ${BENCH_ARGS:-} 2>&1 | tee "$logs/$bench.log"; then
    echo "=== $bench FAILED"; status=1
  fi
done
exit $status
