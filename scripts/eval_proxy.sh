#!/usr/bin/env bash
# The proxy model card's evaluation in one go: train and test splits with randomisation off and on (two
# randomised worlds per clip), and the held-out human clips (retargeted first if missing). Each
# `bfm eval proxy` prints its table and the success of the locomotion + turning acceptance set.
#
#   scripts/eval_proxy.sh [CHECKPOINT] [OUT_DIR]     (defaults: checkpoints/proxy/proxy.pt, reports)
set -euo pipefail
cd "$(dirname "$0")/.."
CKPT=${1:-checkpoints/proxy/proxy.pt}
OUT=${2:-reports}
B=.venv/bin/bfm
mkdir -p "$OUT"
TMP=$(mktemp -d)
for split in train test; do
  "$B" eval proxy "$CKPT" --split "$split" --randomize off --output "$TMP/off.json"
  "$B" eval proxy "$CKPT" --split "$split" --randomize on --repeats 2 --output "$TMP/on.json"
  # one file per split with keys "off" and "on", as reports/README.md describes
  .venv/bin/python -c 'import json, sys; json.dump({**json.load(open(sys.argv[1])), **json.load(open(sys.argv[2]))},
    open(sys.argv[3], "w"), indent=2)' "$TMP/off.json" "$TMP/on.json" "$OUT/proxy_eval_${split}.json"
done
rm -r "$TMP"
"$B" retarget-human --quiet > /dev/null
"$B" eval proxy "$CKPT" --split all --motion-dir .cache/motions/human --randomize off \
  --output "$OUT/proxy_eval_human.json"
