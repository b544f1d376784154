#!/usr/bin/env bash
# GPU step 1: every CUDA test case (pytest -m cuda), with a JUnit report and the slowest cases.
#   bash benchmarks/gpu/cuda_tests.sh LOGDIR [extra pytest arguments, e.g. -k tsdf]
# Run from tests/ so the installed package (with sdt6d_warp.kernels) is imported.
source "$(dirname "$0")/_lib.sh" "$1"; shift
device_header
cd "$repo_root/tests"
step "${CUDA_TESTS_CAP:-520}" cuda-tests python3 -m pytest -m cuda -q -p no:cacheprovider -rfE --durations=25 \
  --junitxml="$gpu_logs/cuda-tests.xml" "$@"
exit $gpu_status
