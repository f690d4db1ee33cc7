#!/usr/bin/env bash
# A small end-to-end run of the obstacle extension's learned policies: an obstacle dataset from
# the avoiding NMPC, att-CLF + CBF (state), att-CLF + CBF (image) and V-E2E trained on it for a
# few hundred steps each, then all three with the classical CBF-CLF-QP on the held-out obstacle
# suite (one training seed: a smoke run, not a result).
#
#     scripts/obstacle_policies.sh [OUT] [EPISODES] [STEPS] [EPOCHS] [EVAL_EPISODES]
#
# Defaults: OUT=runs/obstacle-policies, 40 episodes x 150 steps of data (about 3,900 frames:
# collisions and lane exits end some episodes early), 8 epochs per policy (about 400 steps of
# 8 windows of 8 frames), 20 held-out episodes. Reruns resume the dataset and skip finished
# trainings. PYTHON names the interpreter (default .venv/bin/python).
set -euo pipefail
OUT=${1:-runs/obstacle-policies}
EPISODES=${2:-40}
STEPS=${3:-150}
EPOCHS=${4:-8}
EVAL=${5:-20}
PY=${PYTHON:-.venv/bin/python}
attclf() { PYTHONPATH=src nice -n 19 "$PY" -m attclf.cli "$@"; }

attclf generate --preset demo --obstacles true --episodes "$EPISODES" --steps "$STEPS" --workers 1 \
    --output "$OUT/data" --progress false
for kind in att_clf_cbf_state att_clf_cbf_image v_e2e; do
    if [ ! -f "$OUT/train/$kind/best.pt" ]; then
        attclf train --preset demo --policy.kind "$kind" --data "$OUT/data" --output "$OUT/train/$kind" \
            --epochs "$EPOCHS" --max-batches 100 --warmup-steps 100 --threads 1 --device cpu --progress false
    fi
done
attclf evaluate --scenario obstacles --episodes "$EVAL" --workers 1 --output "$OUT/results.json" --progress false \
    --controller cbf-clf --controller att-clf-cbf-state --controller att-clf-cbf-image --controller v-e2e \
    --checkpoint "att-clf-cbf-state=$OUT/train/att_clf_cbf_state/best.pt" \
    --checkpoint "att-clf-cbf-image=$OUT/train/att_clf_cbf_image/best.pt" \
    --checkpoint "v-e2e=$OUT/train/v_e2e/best.pt"
