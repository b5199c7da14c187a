#!/usr/bin/env bash
# LSTQ, S_assoc, S_cls and id switches of the bundled model on held-out synthetic drives, with and
# without the tracker, and per-scan PQ of both (tracking must not change it).
# Needs scan-synth's drive mode (SemanticKITTI layout, poses.txt + calib.txt + times.txt, instance
# ids that last over each sequence); ten drives of the train split's sequence names (scan-eval scores a
# split's own sequences) with seed 2, which training never used. SYNTH_DRIVE overrides the command.
set -euo pipefail
OUT=${1:-drives_eval}
SYNTH_DRIVE=${SYNTH_DRIVE:-"scan-synth $OUT/data --drive --sequences 00,01,02,03,04,05,06,07,09,10 --frames 50 --seed 2"}
mkdir -p "$OUT"
$SYNTH_DRIVE
SEQS=$(ls "$OUT/data/sequences" | paste -sd, -)
scan-infer "$OUT/data" --sequences "$SEQS" -o "$OUT/pred_scan"
scan-infer "$OUT/data" --sequences "$SEQS" --track -o "$OUT/pred_track"
for p in pred_scan pred_track; do
  scan-eval --data "$OUT/data" --predictions "$OUT/$p" --sequences "$SEQS" --split train --4d -o "$OUT/$p.4d.json" > "$OUT/$p.4d.txt"
  scan-eval --data "$OUT/data" --predictions "$OUT/$p" --sequences "$SEQS" --split train -o "$OUT/$p.json" > "$OUT/$p.txt"
done
