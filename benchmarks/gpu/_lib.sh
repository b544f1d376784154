# Shared by the GPU step scripts: a log folder, a per-command time cap, and one archive at the end.
#   source benchmarks/gpu/_lib.sh LOGDIR
# step CAP_SECONDS NAME CMD...  runs CMD with its output in LOGDIR/NAME.log, killed after CAP_SECONDS,
# so that the script always reaches its end and packs what it has (a GPU call is cut at ten minutes).
set -uo pipefail
gpu_logs=${1:?usage: $0 LOGDIR}
mkdir -p "$gpu_logs"
gpu_status=0
export PYTHONUNBUFFERED=1 WARP_CACHE_PATH=${WARP_CACHE_PATH:-/tmp/warp-cache}
repo_root=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
step() {
  # GPU_CAP_PERCENT scales every cap, to fit a shorter device window
  local cap=$(( $1 * ${GPU_CAP_PERCENT:-100} / 100 )) name=$2; shift 2
  local t0=$SECONDS
  echo "=== $name (cap ${cap}s): $*" | tee -a "$gpu_logs/summary.txt"
  timeout --signal=INT --kill-after=20 "$cap" "$@" > "$gpu_logs/$name.log" 2>&1
  local rc=$?
  echo "=== $name rc=$rc in $((SECONDS - t0))s" | tee -a "$gpu_logs/summary.txt"
  tail -n 25 "$gpu_logs/$name.log"
  [ $rc = 0 ] || gpu_status=1
}
device_header() {
  { date -u; nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.sm --format=csv 2>&1
    python3 -c "import torch, warp; print('torch', torch.__version__, 'cuda', torch.version.cuda, torch.cuda.get_device_name(0)); print('warp', warp.__version__)" 2>&1
  } | tee -a "$gpu_logs/summary.txt"
}
