#!/usr/bin/env bash
# One-pass family (issue #24): generate the one-pass data, then train, one niced process
# at a time, the 8-channel reference widths, the 8-channel half widths and the 1-channel
# coarse variant. Resumable: rerunning the script skips valid shards and finished
# members, and a killed training continues from its state.pt.
#
#   setsid nohup training/run_onepass_family.sh > /work/onepass/logs/family.log 2>&1 &
#   echo 19 > /proc/$!/autogroup; renice 19 -p $!
#
# Environment (all optional):
#   SPEC    dataset spec                      (data_specs/onepass_small.yaml)
#   DATA    dataset root                      (/work/onepass/datasets)
#   MODELS  run directories, one per member   (/work/onepass/runs)
#   PY      python                            (<repo>/.venv/bin/python, else /work/main/.venv/bin/python)
#   CODE    a frozen copy of the repository (o3d_fluidsurf/, training/, data_specs/) to run
#           instead of the working tree (the branch may move while the jobs run)
#   STEPS_REFERENCE, STEPS_HALF, STEPS_COARSE   optimiser steps per member
#   K_MODE  fine or stagger (training/loss.py, fine_K)   (fine)
set -euo pipefail
REPO="$(cd "$(dirname "$0")/.." && pwd)"
SPEC="${SPEC:-data_specs/onepass_small.yaml}"
DATA="${DATA:-/work/onepass/datasets}"
MODELS="${MODELS:-/work/onepass/runs}"
if [[ -z "${PY:-}" ]]; then
  PY="$REPO/.venv/bin/python"
  [[ -x "$PY" ]] || PY=/work/main/.venv/bin/python
fi
CODE="${CODE:-$REPO}"
K_MODE="${K_MODE:-fine}"
cd "$CODE"
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 PYTHONUNBUFFERED=1 PYTHONPATH="$CODE"
NAME="$("$PY" -c "import sys, yaml; print(yaml.safe_load(open(sys.argv[1]))['name'])" "$SPEC")"
log() { echo "[$(date -u +%FT%TZ)] $*"; }
log "code $CODE ($(git -C "$CODE" rev-parse --short HEAD 2>/dev/null || cat "$CODE/COMMIT" 2>/dev/null || echo 'no commit')), python $PY"

log "generate $SPEC into $DATA (one process; valid shards are skipped)"
t0=$(date +%s)
nice -n 19 "$PY" -m training.dataset --spec "$SPEC" --out "$DATA" --jobs 1
log "generation done in $(( $(date +%s) - t0 )) s"

member() {  # name steps inputs channels hidden
  local name=$1 steps=$2 inputs=$3 channels=$4 hidden=$5 out="$MODELS/$NAME-$1"
  if [[ -f "$out/DONE" && -f "$out/model.pt" ]]; then
    log "$name: finished earlier ($out/model.pt)"
    return
  fi
  log "$name: train $inputs input channel(s), $channels / $hidden, K $K_MODE, for $steps steps into $out"
  local t=$(date +%s)
  # --epochs is only an upper bound: --max-steps ends the run (mid-epoch is fine)
  nice -n 19 "$PY" -m training.train --spec "$SPEC" --data "$DATA" --out "$out" \
    --epochs 1000 --max-steps "$steps" --batch 256 --lr 1e-3 --schedule cosine --warmup 300 \
    --inputs "$inputs" --k-mode "$K_MODE" \
    --channels "$channels" --hidden "$hidden" --seed 0 --threads 1 --save-every 100 \
    --no-generate --no-progress
  date -u +%FT%TZ > "$out/DONE"
  log "$name: done in $(( $(date +%s) - t )) s this run"
}

# steps: about 20 min of one core each (measured 0.32 / 0.22 / 0.42 s per step of 256)
member reference "${STEPS_REFERENCE:-3500}" 8 16,32,32,64 64,32
member half      "${STEPS_HALF:-5500}"      8 8,16,16,32  32,16
member coarse    "${STEPS_COARSE:-2800}"    1 16,32,32,64 64,32
log "all members done"
