#!/usr/bin/env bash
# LSTQ, S_assoc, S_cls and id switches of the bundled model on held-out synthetic drives, with and
# without the tracker, and per-scan PQ of both (tracking must not change it).
# Needs scan-synth's drive mode (SemanticKITTI layout, poses.txt + calib.txt + times.txt, instance
# ids that last over each sequence). Set SYNTH_DRIVE to its exact command line if it differs.
set -euo pipefail
OUT=${1:-drives_eval}
SYNTH_DRIVE=${SYNTH_DRIVE:-"scan-synth $OUT/data --drive --sequences 08,09,10,11,12,13,14,15,16,17 --frames 50 --seed 2"}
mkdir -p "$OUT"
$SYNTH_DRIVE
SEQS=$(ls "$OUT/data/sequences" | paste -sd, -)
scan-infer "$OUT/data" --sequences "$SEQS" -o "$OUT/pred_scan"
scan-infer "$OUT/data" --sequences "$SEQS" --track -o "$OUT/pred_track"
for p in pred_scan pred_track; do
  scan-eval --data "$OUT/data" --predictions "$OUT/$p" --sequences "$SEQS" --split valid --4d -o "$OUT/$p.4d.json" | head -5
  scan-eval --data "$OUT/data" --predictions "$OUT/$p" --sequences "$SEQS" --split valid -o "$OUT/$p.json" | head -8
done
