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
# shellcheck source=training/family_lib.sh
source "$REPO/training/family_lib.sh"

generate_data
one_pass() {  # name steps inputs channels hidden
  member "$1" "$2" "$3 input channel(s), $4 / $5, K $K_MODE" \
    --inputs "$3" --k-mode "$K_MODE" --channels "$4" --hidden "$5"
}
# steps: about 20 min of one core each (measured 0.32 / 0.22 / 0.42 s per step of 256)
one_pass reference "${STEPS_REFERENCE:-3500}" 8 16,32,32,64 64,32
one_pass half      "${STEPS_HALF:-5500}"      8 8,16,16,32  32,16
one_pass coarse    "${STEPS_COARSE:-2800}"    1 16,32,32,64 64,32
log "all members done"
