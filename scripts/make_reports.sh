#!/usr/bin/env bash
# Everything under reports/ that comes from a trained BFM, in one go (the command the reports name):
#   the paper's Tables III and IV (reports/tables), the composition sweep (reports/composition), the t-SNE
#   of latents (reports/tsne), residual learning versus PPO from scratch on a held-out clip
#   (reports/residual), and the paper's claims checked against all of these (reports/claims.md and the
#   table in reports/README.md). The tables are made with randomisation off (TABLES_OUT) and on
#   (TABLES_OUT/randomized). Baseline rows come from policy files given as BASELINE_<NAME>=path (see
#   scripts/train_baselines.sh), or every <name>.pt found in BASELINES=<dir> (default checkpoints/baselines);
#   rows without one say "not trained". TABLES_OUT picks the tables' folder (default reports/tables);
#   TABLES_ARGS adds options to `bfm eval tables` (e.g. "--config.max-seconds 10" for quick tables).
#
#   BFM=checkpoints/bfm/bfm.pt PROXY=checkpoints/proxy/proxy.pt scripts/make_reports.sh [tables compose tsne residual claims]
set -euo pipefail
cd "$(dirname "$0")/.."
BFM_FILE=${BFM:-checkpoints/bfm/bfm.pt}
PROXY_FILE=${PROXY:-checkpoints/proxy/proxy.pt}
# COMPOSE_CLIPS: the composition sweep's clips, names separated by spaces (default: training clips, a jog,
# a walk, a sidestep and a turn on the spot)
COMPOSE_DEFAULT="jog_forward_loop_003__A021 walk_forward_loop_002__A022 walk_sideway_left_loop_002__A021"
COMPOSE_DEFAULT+=" idle_turn_360_001__A047"
read -r -a COMPOSE_CLIPS <<< "${COMPOSE_CLIPS:-$COMPOSE_DEFAULT}"
RESIDUAL_CLIP=${RESIDUAL_CLIP:-jog_backward_loop_003__A023}  # test split: never seen in training
RESIDUAL_ITERATIONS=${RESIDUAL_ITERATIONS:-300}
RUNS=${RUNS:-runs}
BASELINES=${BASELINES:-checkpoints/baselines}  # the committed baselines (checkpoints/baselines/MODEL_CARD.md)
TABLES_OUT=${TABLES_OUT:-reports/tables}
read -r -a TABLES_ARGS <<< "${TABLES_ARGS:-}"
STEPS=("$@")
[ ${#STEPS[@]} -eq 0 ] && STEPS=(tables compose tsne residual claims)
B=.venv/bin/bfm
for step in "${STEPS[@]}"; do
  case "$step" in
    tables)
      models=(--config.models.proxy "$PROXY_FILE" --config.models.bfm "$BFM_FILE")
      for name in bfm_matched specialist_tracking specialist_vr specialist_locomotion hover scratch; do
        var="BASELINE_${name^^}"
        file=${!var:-}
        [ -z "$file" ] && [ -f "$BASELINES/$name.pt" ] && file="$BASELINES/$name.pt"
        [ -n "$file" ] && models+=(--config.models."${name//_/-}" "$file")
      done
      "$B" eval tables "${models[@]}" "${TABLES_ARGS[@]}" --output "$TABLES_OUT"
      "$B" eval tables "${models[@]}" "${TABLES_ARGS[@]}" --config.randomize --output "$TABLES_OUT/randomized" ;;
    compose)
      "$B" eval compose "$BFM_FILE" --clips "${COMPOSE_CLIPS[@]}" --output reports/composition ;;
    tsne)
      "$B" tsne --checkpoint "$BFM_FILE" --output reports/tsne ;;
    residual)
      common=(--config.clip "$RESIDUAL_CLIP" --iterations "$RESIDUAL_ITERATIONS" --no-progress
              --config.run.max-iterations "$RESIDUAL_ITERATIONS" --config.run.update-threads 1)
      for base in bfm none; do
        dir="$RUNS/residual_$base"
        resume=()
        [ -f "$dir/checkpoints/latest.pt" ] && resume=(--resume)
        "$B" train residual "${common[@]}" "${resume[@]}" --config.base "$base" \
          --config.bfm-checkpoint "$BFM_FILE" --log-dir "$dir"
      done
      "$B" report compare "$RUNS/residual_bfm" "$RUNS/residual_none" \
        --labels "residual on the frozen BFM" "PPO from scratch" \
        --title "New clip $RESIDUAL_CLIP: residual learning vs scratch, same budget" \
        --output reports/residual/residual_vs_scratch.png ;;
    claims)
      "$B" report claims --tables "$TABLES_OUT/tables.json" "$TABLES_OUT/randomized/tables.json" \
        --residual reports/residual/residual_vs_scratch.json --readme reports/README.md ;;
    *) echo "unknown step '$step' (tables, compose, tsne, residual, claims)" >&2; exit 2 ;;
  esac
done
