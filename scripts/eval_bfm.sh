#!/usr/bin/env bash
# The BFM model card's evaluation in one run, beside its teacher: motion tracking (full mask) on the train
# split with randomisation off and on (four worlds per clip) and on the test split, and the encoder's path on
# the train split; three-point VR and velocity locomotion on the train split; velocity commands from a
# standing start (off and on); the deployable path's latency. Each step prints its table and writes one JSON under OUT_DIR.
#
#   scripts/eval_bfm.sh [BFM] [TEACHER] [OUT_DIR]
#   (defaults: checkpoints/bfm/bfm.pt, checkpoints/proxy/proxy.pt, reports/bfm)
set -euo pipefail
cd "$(dirname "$0")/.."
BFM=${1:-checkpoints/bfm/bfm.pt}
TEACHER=${2:-checkpoints/proxy/proxy.pt}
OUT=${3:-reports/bfm}
B=.venv/bin/bfm
mkdir -p "$OUT"
"$B" eval proxy "$TEACHER" --split train --randomize off --output "$OUT/teacher_train_off.json"
"$B" eval bfm "$BFM" --mode tracking --split train --randomize off --output "$OUT/bfm_train_off.json"
"$B" eval proxy "$TEACHER" --split train --randomize on --repeats 4 --output "$OUT/teacher_train_on.json"
"$B" eval bfm "$BFM" --mode tracking --split train --randomize on --repeats 4 --output "$OUT/bfm_train_on.json"
"$B" eval proxy "$TEACHER" --split test --randomize off --output "$OUT/teacher_test_off.json"
"$B" eval bfm "$BFM" --mode tracking --split test --randomize off --output "$OUT/bfm_test_off.json"
# the encoder's path of the same model (privileged state): how much of the gap to the teacher is the prior's
"$B" eval bfm "$BFM" --mode tracking --split train --randomize off --latent posterior \
  --output "$OUT/bfm_posterior_train_off.json"
"$B" eval bfm "$BFM" --mode vr --split train --randomize off --output "$OUT/bfm_vr_train_off.json"
"$B" eval bfm "$BFM" --mode locomotion --split train --randomize off --output "$OUT/bfm_locomotion_train_off.json"
"$B" eval commands "$BFM" --randomize both --teacher "$TEACHER" --output "$OUT/bfm_commands.json"
.venv/bin/python benchmarks/bfm_inference.py --checkpoint "$BFM" | tee "$OUT/latency.txt"
