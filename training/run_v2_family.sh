#!/usr/bin/env bash
# Model v2 family (issue #16): generate the v2 data, then train the reference, half and
# "w12" widths on it, one niced process at a time. Resumable: rerunning the script skips
# valid shards and finished models, and a killed training continues from its state.pt.
#
#   nohup training/run_v2_family.sh > datasets/v2_family.log 2>&1 &
#
# Environment (all optional):
#   SPEC    dataset spec                      (data_specs/v2_small.yaml)
#   DATA    dataset root                      (<repo>/datasets)
#   MODELS  run directories, one per member   (<repo>/datasets/models)
#   PY      python                            (<repo>/.venv/bin/python)
#   CODE    a frozen copy of the repository (o3d_fluidsurf/, training/, data_specs/) to run
#           instead of the working tree, e.g. while the package is being restructured
#   STEPS_REFERENCE, STEPS_W12, STEPS_HALF    optimiser steps per member (3000/4500/7500:
#           about 20-25 min each on one niced core of the 2-core AMD EPYC Zen 3 machine)
set -euo pipefail
REPO="$(cd "$(dirname "$0")/.." && pwd)"
SPEC="${SPEC:-data_specs/v2_small.yaml}"
DATA="${DATA:-$REPO/datasets}"
MODELS="${MODELS:-$REPO/datasets/models}"
PY="${PY:-$REPO/.venv/bin/python}"
CODE="${CODE:-$REPO}"
cd "$CODE"
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 PYTHONUNBUFFERED=1
NAME="$("$PY" -c "import sys, yaml; print(yaml.safe_load(open(sys.argv[1]))['name'])" "$SPEC")"
log() { echo "[$(date -u +%FT%TZ)] $*"; }

log "generate $SPEC into $DATA (one process; valid shards are skipped)"
t0=$(date +%s)
nice -n 19 "$PY" -m training.dataset --spec "$SPEC" --out "$DATA" --jobs 1
log "generation done in $(( $(date +%s) - t0 )) s"

member() {  # name steps channels hidden
  local name=$1 steps=$2 channels=$3 hidden=$4 out="$MODELS/$NAME-$1"
  if [[ -f "$out/DONE" && -f "$out/model.pt" ]]; then
    log "$name: finished earlier ($out/model.pt)"
    return
  fi
  log "$name: train $channels / $hidden for $steps steps into $out"
  local t=$(date +%s)
  # --epochs is only an upper bound: --max-steps ends the run (mid-epoch is fine)
  nice -n 19 "$PY" -m training.train --spec "$SPEC" --data "$DATA" --out "$out" \
    --epochs 1000 --max-steps "$steps" --batch 256 --lr 1e-3 --schedule cosine --warmup 300 \
    --channels "$channels" --hidden "$hidden" --seed 0 --threads 1 --save-every 100 \
    --no-generate --no-progress
  date -u +%FT%TZ > "$out/DONE"
  log "$name: done in $(( $(date +%s) - t )) s this run"
}

member reference "${STEPS_REFERENCE:-3000}" 16,32,32,64 64,32
member half      "${STEPS_HALF:-7500}"      8,16,16,32  32,16
member w12       "${STEPS_W12:-4500}"       12,24,24,48 48,24
log "all members done"
