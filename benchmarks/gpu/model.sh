#!/usr/bin/env bash
# GPU step 3: the network (forward, forward + backward, peak memory at 2 mm), the attention and a whole scene.
#   bash benchmarks/gpu/model.sh LOGDIR
source "$(dirname "$0")/_lib.sh" "$1"
device_header
cd "$repo_root/benchmarks"
step 80  model     python3 bench_model.py --device cuda:0 --representation tsdf --voxel 0.002
step 35  attention python3 bench_attention.py --device cuda:0
step 25  attention-bf16 python3 bench_attention.py --device cuda:0 --amp
step 70  pipeline  python3 bench_pipeline.py --device cuda:0
exit $gpu_status
