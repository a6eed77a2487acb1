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
# PY, CODE (a frozen copy of o3d_fluidsurf/, training/, data_specs/), STEPS (400), LR (3e-4).
set -euo pipefail
REPO="$(cd "$(dirname "$0")/.." && pwd)"
SPEC="${SPEC:-data_specs/spray_small.yaml}" DATA="${DATA:-/work/spray2/datasets}"
MODELS="${MODELS:-/work/spray2/runs}" PY="${PY:-/work/main/.venv/bin/python}" CODE="${CODE:-$REPO}"
# shellcheck source=training/family_lib.sh
source "$REPO/training/family_lib.sh"

generate_data
# the later options override family_lib's (--lr 1e-3, --warmup 300): a fine-tuning
member ft "${STEPS:-400}" "onepass-reference widened to 16 inputs (m_c, rho_R1.5)" \
  --lr "${LR:-3e-4}" --warmup 100 --inputs 16 --k-mode fine --channels 16,32,32,64 --hidden 64,32 \
  --init o3d_fluidsurf/model/weights/onepass-reference.pt
