#!/usr/bin/env bash
# The baselines of the paper's Tables III and IV, trained at one sample budget (PPO / DAgger iterations of
# 256 worlds x 24 steps; 1630 iterations are 10.0 M samples), each with the BFM's default recipe but its masks:
#   bfm_matched: the BFM itself (Bernoulli masks with the curriculum) from scratch, the row at the same budget
#   specialist_{tracking,vr,locomotion}: DAgger from the proxy under that mode's fixed mask
#   hover: DAgger under HOVER's two-stage masks (a mode, then sparsity within it)
#   scratch: the BFM's CVAE trained by PPO, no proxy (bfm train bfm-scratch)
# Each run is resumable: run the script again and it continues where it stopped (max-iterations caps it).
# Each trains on one core (physics, collection and update single-threaded). Policy files go to
# $RUNS/<name>.pt for `bfm eval tables --config.models.<name> $RUNS/<name>.pt`.
#
#   scripts/train_baselines.sh [ITERATIONS] [NAME ...]     (default 1630 iterations, every baseline)
set -euo pipefail
cd "$(dirname "$0")/.."
ITERATIONS=${1:-1630}
shift || true
NAMES=("$@")
[ ${#NAMES[@]} -eq 0 ] && NAMES=(bfm_matched specialist_tracking specialist_vr specialist_locomotion hover scratch)
PROXY=${PROXY:-checkpoints/proxy/proxy.pt}
RUNS=${RUNS:-runs/baselines}
# Extra DAgger options for every distilled row (e.g. DAGGER_ARGS="--config.dagger.prior-rollout-fraction 0")
read -r -a DAGGER_ARGS <<< "${DAGGER_ARGS:-}"
BFM=.venv/bin/bfm
mkdir -p "$RUNS"
common=(--iterations "$ITERATIONS" --no-progress --config.run.max-iterations "$ITERATIONS"
        --config.run.update-threads 1 --config.run.torch-threads 1 --config.env.nthread 1)
for name in "${NAMES[@]}"; do
  dir="$RUNS/$name"
  resume=()
  [ -f "$dir/checkpoints/latest.pt" ] && resume=(--resume)
  echo "== $name ($ITERATIONS iterations) -> $dir"
  case "$name" in
    bfm_matched)
      "$BFM" train bfm --proxy "$PROXY" --log-dir "$dir" "${common[@]}" "${resume[@]}" "${DAGGER_ARGS[@]}"
      "$BFM" train export-bfm "$dir" --half --output "$RUNS/$name.pt" ;;
    specialist_tracking|specialist_vr|specialist_locomotion)
      "$BFM" train bfm --proxy "$PROXY" --log-dir "$dir" "${common[@]}" "${resume[@]}" \
        --config.masks.strategy fixed --config.masks.mode "${name#specialist_}" "${DAGGER_ARGS[@]}"
      "$BFM" train export-bfm "$dir" --half --output "$RUNS/$name.pt" ;;
    hover)
      "$BFM" train bfm --proxy "$PROXY" --log-dir "$dir" "${common[@]}" "${resume[@]}" \
        --config.masks.strategy hover "${DAGGER_ARGS[@]}"
      "$BFM" train export-bfm "$dir" --half --output "$RUNS/$name.pt" ;;
    scratch)
      "$BFM" train bfm-scratch --log-dir "$dir" "${common[@]}" "${resume[@]}" --output "$RUNS/$name.pt" ;;
    *) echo "unknown baseline '$name'" >&2; exit 2 ;;
  esac
done
