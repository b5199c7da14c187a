#!/usr/bin/env bash
# LSTQ, S_assoc, S_cls, id switches and per-scan PQ of the bundled model on held-out synthetic
# drives: the scans' own ids, the tracker, oracle association (what holds S_assoc), and the
# tracker on ground-truth segmentation, for the post-processing before (40 points, score 0.3) and
# now (the defaults), with the tracker's defaults (TRACKERS="--tracker gate=class,max_distance=2"
# adds its earlier gate: same class, 2 m); then scan-eval --4d on the tracked labels written
# (post-processing and tracker defaults), as a cross-check.
# Ten drives of the train split's sequence names (scan-eval scores a split's own sequences) with
# seed 2, which training never used. SYNTH_DRIVE overrides the generator command; the graph
# outputs are cached under OUT/cache (about 20 MB a scan), so a rerun only re-scores.
set -euo pipefail
OUT=${1:-drives_eval}
SEQS=${SEQS:-00,01,02,03,04,05,06,07,09,10}
FRAMES=${FRAMES:-50}
SYNTH_DRIVE=${SYNTH_DRIVE:-"scan-synth $OUT/data --drive --sequences $SEQS --frames $FRAMES --seed 2"}
HERE=$(cd "$(dirname "$0")" && pwd)
mkdir -p "$OUT"
[ -f "$OUT/data/synth.json" ] || $SYNTH_DRIVE
BEFORE=min_instance_points=40,instance_min_score=0.3,small_instance_points=0
NOW=min_instance_points=10,instance_min_score=0.3,small_instance_points=40,small_instance_min_score=0.5
python "$HERE/drive_assoc.py" "$OUT/data" --sequences "$SEQS" --cache "$OUT/cache" --write "$OUT/tracked" \
  --setting "$NOW" --setting "$BEFORE" --tracker "" ${TRACKERS:-} \
  -o "$OUT/drive_assoc.json" > "$OUT/drive_assoc.txt"
scan-eval --data "$OUT/data" --predictions "$OUT/tracked/$NOW" --sequences "$SEQS" --split train --4d \
  -o "$OUT/tracked.4d.json" > "$OUT/tracked.4d.txt"
cat "$OUT/drive_assoc.txt" "$OUT/tracked.4d.txt"
