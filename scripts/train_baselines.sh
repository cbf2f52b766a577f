#!/usr/bin/env bash
# The baselines of the paper's Tables III and IV, trained at one sample budget (PPO / DAgger iterations of
# 256 worlds x 24 steps) so they compare with a BFM snapshot of the same budget:
#   specialist_{tracking,vr,locomotion}: DAgger from the proxy under that mode's fixed mask
#   hover: DAgger under HOVER's two-stage masks (a mode, then sparsity within it)
#   scratch: the BFM's CVAE trained by PPO, no proxy (bfm train bfm-scratch)
# Each run is resumable: run the script again and it continues where it stopped (max-iterations caps it).
# Policy files go to $RUNS/<name>.pt for `bfm eval tables --config.models.<name> $RUNS/<name>.pt`.
#
#   scripts/train_baselines.sh [ITERATIONS] [NAME ...]     (default 450 iterations, every baseline)
set -euo pipefail
cd "$(dirname "$0")/.."
ITERATIONS=${1:-450}
shift || true
NAMES=("$@")
[ ${#NAMES[@]} -eq 0 ] && NAMES=(specialist_vr hover specialist_locomotion scratch specialist_tracking)
PROXY=${PROXY:-checkpoints/proxy/proxy.pt}
RUNS=${RUNS:-runs/baselines}
THRESHOLD=${THRESHOLD:-65}  # mask-curriculum episode length, as the BFM was trained
# Extra DAgger options, to match the recipe of the BFM snapshot compared against (e.g. the iteration-450
# snapshot predates prior-path rollouts: DAGGER_ARGS="--config.dagger.prior-rollout-fraction 0").
read -r -a DAGGER_ARGS <<< "${DAGGER_ARGS:-}"
BFM=.venv/bin/bfm
mkdir -p "$RUNS"
common=(--iterations "$ITERATIONS" --no-progress --config.run.max-iterations "$ITERATIONS"
        --config.run.update-threads 1 --config.env.compile-tensor-ops)
for name in "${NAMES[@]}"; do
  dir="$RUNS/$name"
  resume=()
  [ -f "$dir/checkpoints/latest.pt" ] && resume=(--resume)
  echo "== $name ($ITERATIONS iterations) -> $dir"
  case "$name" in
    specialist_tracking|specialist_vr|specialist_locomotion)
      "$BFM" train bfm --proxy "$PROXY" --log-dir "$dir" "${common[@]}" "${resume[@]}" \
        --config.masks.strategy fixed --config.masks.mode "${name#specialist_}" "${DAGGER_ARGS[@]}"
      "$BFM" train export-bfm "$dir" --output "$RUNS/$name.pt" ;;
    hover)
      "$BFM" train bfm --proxy "$PROXY" --log-dir "$dir" "${common[@]}" "${resume[@]}" \
        --config.masks.strategy hover --config.masks.episode-length-threshold "$THRESHOLD" "${DAGGER_ARGS[@]}"
      "$BFM" train export-bfm "$dir" --output "$RUNS/$name.pt" ;;
    scratch)
      "$BFM" train bfm-scratch --log-dir "$dir" "${common[@]}" "${resume[@]}" \
        --config.masks.episode-length-threshold "$THRESHOLD" --output "$RUNS/$name.pt" ;;
    *) echo "unknown baseline '$name'" >&2; exit 2 ;;
  esac
done
