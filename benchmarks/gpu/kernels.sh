#!/usr/bin/env bash
# GPU step 2: the kernel benchmarks, each beside its anchor in the same run (issue targets in RESULTS.md).
#   bash benchmarks/gpu/kernels.sh LOGDIR
source "$(dirname "$0")/_lib.sh" "$1"
device_header
cd "$repo_root/benchmarks"
step 60  tsdf        python3 bench_tsdf.py --device cuda:0
step 140 sparse-conv python3 bench_sparse_conv.py --device cuda:0 --scenes bin2mm,bin1.25mm --channels 64
step 40  sparse-ops  python3 bench_sparse_ops.py --device cuda:0
step 60  postprocess python3 bench_postprocess.py --device cuda:0
step 30  synth       python3 bench_synth.py --device cuda:0
step 25  metrics     python3 bench_metrics.py --device cuda:0
exit $gpu_status
