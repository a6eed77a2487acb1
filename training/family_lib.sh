# Shared by the run_*_family.sh scripts (source it once SPEC, DATA, MODELS, PY and CODE
# are set): the environment, a log line, the data generation and one member's training.
cd "$CODE"
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 PYTHONUNBUFFERED=1 PYTHONPATH="$CODE"
NAME="$("$PY" -c "import sys, yaml; print(yaml.safe_load(open(sys.argv[1]))['name'])" "$SPEC")"
log() { echo "[$(date -u +%FT%TZ)] $*"; }
log "code $CODE ($(git -C "$CODE" rev-parse --short HEAD 2>/dev/null || cat "$CODE/COMMIT" 2>/dev/null || echo 'no commit')), python $PY"

generate_data() {
  log "generate $SPEC into $DATA (one process; valid shards are skipped)"
  local t0=$(date +%s)
  nice -n 19 "$PY" -m training.dataset --spec "$SPEC" --out "$DATA" --jobs 1
  log "generation done in $(( $(date +%s) - t0 )) s"
}

member() {  # name steps "what it is, for the log" [more training.train options]
  local name=$1 steps=$2 what=$3 out="$MODELS/$NAME-$1"
  shift 3
  if [[ -f "$out/DONE" && -f "$out/model.pt" ]]; then
    log "$name: finished earlier ($out/model.pt)"
    return
  fi
  log "$name: train $what for $steps steps into $out"
  local t=$(date +%s)
  # --epochs is only an upper bound: --max-steps ends the run (mid-epoch is fine)
  nice -n 19 "$PY" -m training.train --spec "$SPEC" --data "$DATA" --out "$out" \
    --epochs 1000 --max-steps "$steps" --batch 256 --lr 1e-3 --schedule cosine --warmup 300 \
    --seed 0 --threads 1 --save-every 100 --no-generate --no-progress "$@"
  date -u +%FT%TZ > "$out/DONE"
  log "$name: done in $(( $(date +%s) - t )) s this run"
}
