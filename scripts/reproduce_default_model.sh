#!/usr/bin/env bash
# Retrain a model of the bundled default's kind from scratch, export it and score it as the model
# card scores the shipped one: the `small` configuration, 400 synthetic training scans of today's
# scan-synth, sensor domain randomisation, batch 2 on CPU, then the 40 held-out synthetic scans
# (and the real SemanticKITTI sample when $SCAN_LPS_SAMPLE_DIR names it).
#
#   scripts/reproduce_default_model.sh                    # the full schedule (see models/MODEL_CARD.md)
#   STEPS=100 FRAMES=4 VAL_FRAMES=8 scripts/reproduce_default_model.sh   # a short check of the chain
#
# Settings (environment): WORK (run folder, default runs/reproduce), FRAMES (training scans per
# sequence 00..07, default 50), VAL_FRAMES (held-out scans of sequence 08, default 40), STEPS
# (optimiser steps, default 5400), THREADS (torch threads, default 2), SEED (default 0).
# Needs the train and export extras: pip install -e '.[export]'. Every step prints what it wrote.
set -euo pipefail

WORK=${WORK:-runs/reproduce}
FRAMES=${FRAMES:-50}
VAL_FRAMES=${VAL_FRAMES:-40}
STEPS=${STEPS:-5400}
THREADS=${THREADS:-2}
SEED=${SEED:-0}
# Epochs only bound the run; --max-steps sets its length and the one-cycle schedule spans it.
SCANS=$((8 * FRAMES))
EPOCHS=$(( (2 * STEPS + SCANS - 1) / SCANS ))

mkdir -p "$WORK"
scan-synth "$WORK/synth_train" --sequences 00,01,02,03,04,05,06,07 --frames "$FRAMES" --seed 1 -q
scan-synth "$WORK/synth_val" --sequences 08 --frames "$VAL_FRAMES" --seed 2 -q

# The run folder is reused with --resume, so an interrupted run continues where it stopped.
resume=()
[[ -f "$WORK/run/checkpoint.pt" ]] && resume=(--resume)
scan-train --data "$WORK/synth_train" --split train --config small --epochs "$EPOCHS" --batch-size 2 \
    --max-steps "$STEPS" --threads "$THREADS" --seed "$SEED" --passive-wait --randomise \
    --checkpoint-every 100 -o "$WORK/run" "${resume[@]}"

verify=()
real=""
if [[ -n "${SCAN_LPS_SAMPLE_DIR:-}" ]]; then
    real="$SCAN_LPS_SAMPLE_DIR/sequences/00/velodyne/000000.bin"
    verify=(--verify-scan "$real")
fi
scan-export --checkpoint "$WORK/run/checkpoint.pt" -o "$WORK/model.onnx" --verify "${verify[@]}"

scan-infer "$WORK/synth_val" --split valid -m "$WORK/model.onnx" -o "$WORK/pred_synth" -q
scan-eval --data "$WORK/synth_val" --predictions "$WORK/pred_synth" --split valid \
    -o "$WORK/synthetic_heldout.json"

if [[ -n "$real" ]]; then
    scan-infer "$SCAN_LPS_SAMPLE_DIR" --sequences 00 -m "$WORK/model.onnx" -o "$WORK/pred_real" -q
    scan-eval --data "$SCAN_LPS_SAMPLE_DIR" --predictions "$WORK/pred_real" --split train \
        --sequences 00 -o "$WORK/real_sample.json"
fi
