#!/usr/bin/env bash
# Spray member (issue #25): generate data_specs/spray_small.yaml (16 channels: m_c and rho_R1.5
# of the 8 staggers), then fine-tune onepass-reference on it with conv0 widened to the 16
# channels (the density channels' weights start at zero: training/train.py, widened_state).
# Resumable: rerunning skips valid shards, and a killed training continues from its state.pt.
#
#   setsid nohup training/run_spray.sh > /work/spray2/logs/spray.log 2>&1 &
#   echo 19 > /proc/$!/autogroup; renice 19 -p $!
#
# Environment (all optional): SPEC, DATA (/work/spray2/datasets), MODELS (/work/spray2/runs),
# PY, CODE (a frozen copy of o3d_fluidsurf/, training/, data_specs/), STEPS (1500), LR (3e-4).
set -euo pipefail
REPO="$(cd "$(dirname "$0")/.." && pwd)"
SPEC="${SPEC:-data_specs/spray_small.yaml}"
DATA="${DATA:-/work/spray2/datasets}"
MODELS="${MODELS:-/work/spray2/runs}"
PY="${PY:-/work/main/.venv/bin/python}"
CODE="${CODE:-$REPO}"
cd "$CODE"
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 PYTHONUNBUFFERED=1 PYTHONPATH="$CODE"
log() { echo "[$(date -u +%FT%TZ)] $*"; }
log "code $CODE ($(cat "$CODE/COMMIT" 2>/dev/null || git -C "$CODE" rev-parse --short HEAD)), python $PY"
t0=$(date +%s)
nice -n 19 "$PY" -m training.dataset --spec "$SPEC" --out "$DATA" --jobs 1
log "generation done in $(( $(date +%s) - t0 )) s"
out="$MODELS/spray-ft"
if [[ -f "$out/DONE" && -f "$out/model.pt" ]]; then log "spray-ft: finished earlier"; exit 0; fi
t=$(date +%s)
log "spray-ft: fine-tune onepass-reference widened to 16 inputs, ${STEPS:-1500} steps into $out"
nice -n 19 "$PY" -m training.train --spec "$SPEC" --data "$DATA" --out "$out" \
  --epochs 1000 --max-steps "${STEPS:-1500}" --batch 256 --lr "${LR:-3e-4}" --schedule cosine --warmup 100 \
  --inputs 16 --k-mode fine --channels 16,32,32,64 --hidden 64,32 --seed 0 --threads 1 --save-every 100 \
  --init o3d_fluidsurf/model/weights/onepass-reference.pt --no-generate --no-progress
date -u +%FT%TZ > "$out/DONE"
log "spray-ft: done in $(( $(date +%s) - t )) s this run"
