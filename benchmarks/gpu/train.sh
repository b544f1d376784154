#!/usr/bin/env bash
# GPU step 4: training in pieces under ten minutes, each resumed from the last piece's checkpoint.
#   bash benchmarks/gpu/train.sh LOGDIR RUN SECONDS [sdt6d train options, e.g. --config synthetic-2mm.yaml --set ...]
# RUN/last.pt, when present, is resumed (carry it into the call: a fresh machine has nothing); the
# run's last.pt, best.pt, validation.png and config.yaml are copied to LOGDIR at the end, so the
# next call can carry them back in.
source "$(dirname "$0")/_lib.sh" "$1"
run=${2:?usage: train.sh LOGDIR RUN SECONDS [options]}
seconds=${3:?usage: train.sh LOGDIR RUN SECONDS [options]}
shift 3
device_header
resume=()
[ -f "$run/last.pt" ] && resume=(--resume "$run/last.pt")
step $((seconds + 90)) train sdt6d train --out "$run" --device cuda:0 --time-limit "$seconds" --no-progress \
  "${resume[@]}" "$@"
for f in last.pt best.pt validation.png config.yaml; do [ -f "$run/$f" ] && cp "$run/$f" "$gpu_logs/"; done
exit $gpu_status
