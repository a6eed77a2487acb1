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
# shellcheck source=training/family_lib.sh
source "$REPO/training/family_lib.sh"

generate_data
member reference "${STEPS_REFERENCE:-3000}" "16,32,32,64 / 64,32" --channels 16,32,32,64 --hidden 64,32
member half      "${STEPS_HALF:-7500}"      "8,16,16,32 / 32,16"  --channels 8,16,16,32 --hidden 32,16
member w12       "${STEPS_W12:-4500}"       "12,24,24,48 / 48,24" --channels 12,24,24,48 --hidden 48,24
log "all members done"
