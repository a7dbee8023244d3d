#!/usr/bin/env bash
# Issue 18: stage 2 with the refiner as teacher (pseudo-labels) against the paper's direct L_self, on the setup of the
# stage-2 runs of docs/network.md (the same stage-1 network, the same unlabeled target frames, the same held-out
# frames). Run from the repository root with the project's venv on PATH; every size and path is a variable below
# (override any from the environment). OUT gets the runs, the paired comparisons (*.json) and timings.txt. The
# reduced-scale runs of docs/evidence/network/teacher_600/ are scripts/evidence/teacher_600.sh.
#
#   1. the pseudo-label pass alone (--labels-only, REFINE_WORKERS processes): teacher detections refined, the
#      confidence rule, OUT/pseudo_labels/quality.md against the split's ground truth (read for that table only);
#   2. fine-tuning on those pseudo-labels (--teacher refine, the cache of 1 reused);
#   3. direct L_self fine-tuning (--teacher direct) with the same epochs;
#   4. stage 1 vs each, and teacher vs direct, on N_HELDOUT held-out frames (sign test), with
#      scripts/evidence/compare_checkpoints.py.
set -euo pipefail

ROOT=${ROOT:-/tmp/poserefine-evidence}       # run.sh's OUT: the JSON files record paths under it as $OUT/...
OUT=${OUT:-$ROOT/teacher}
DATA=${DATA:-$ROOT/data/can}                                       # BOP root with the splits below
STAGE1=${STAGE1:-$ROOT/stage1_narrow/model.pt}                     # the stage-1 network (teacher and start)
UNLABELED=${UNLABELED:-train_target_narrow_2400}                   # fine-tuning frames (labels never read for training)
EVAL=${EVAL:-test_target_narrow}                                   # evaluated before training and after every epoch
MAX_EVAL=${MAX_EVAL:-100}                                          # images of EVAL per evaluation
HELDOUT=${HELDOUT:-test_target_narrow_500}                         # the paired comparison's frames
N_HELDOUT=${N_HELDOUT:-500}
EPOCHS=${EPOCHS:-2}                                                # the same for both modes
BATCH=${BATCH:-3}
LR_DIRECT=${LR_DIRECT:-3e-5}                                       # the lr of the direct run that worked
LR_TEACHER=${LR_TEACHER:-1e-4}                                     # the paper's stage-2 lr for the supervised terms
SCORE=${SCORE:-0.05}                                               # teacher score threshold of the recorded runs
REFINE_WORKERS=${REFINE_WORKERS:-2}                                # processes of the pseudo-label pass
REFINE_ITERS=${REFINE_ITERS:-200}                                  # refine's defaults otherwise
REFINE_HYPOTHESES=${REFINE_HYPOTHESES:-4}
LOSS_QUANTILE=${LOSS_QUANTILE:-}                                   # e.g. 0.8: also reject the worst-loss 20 %
KEEP_FLAGGED=${KEEP_FLAGGED:-}                                     # 1: accept flagged poses (teacher masks spill)
SELF_WEIGHT=${SELF_WEIGHT:-0}                                      # L_self beside the pseudo-label terms
THREADS=${THREADS:-1}                                              # torch threads per process

export OMP_NUM_THREADS=$THREADS
mkdir -p "$OUT"
TIMINGS=$OUT/timings.txt

timed() {  # timed NAME COMMAND...: run COMMAND, append its wall and CPU seconds (children included) to TIMINGS
    local name=$1
    shift
    local TIMEFORMAT="$name: %R s wall, %U s user, %S s sys"
    { time "$@" 2>&3; } 3>&2 2>>"$TIMINGS"
}

# no AlexNet weights can be downloaded here: the perceptual term is off in the refiner and in L_self, as in the
# recorded stage-2 runs
COMMON=(poserefine finetune "$DATA" --split "$UNLABELED" --model "$STAGE1" --eval-split "$EVAL"
        --max-eval-images "$MAX_EVAL" --epochs "$EPOCHS" --batch-size "$BATCH" --score-threshold "$SCORE"
        --disable perceptual)
TEACHER=(--teacher refine --pseudo-labels "$OUT/pseudo_labels" --refine-workers "$REFINE_WORKERS"
         --refine-iters "$REFINE_ITERS" --refine-hypotheses "$REFINE_HYPOTHESES" --refine-disable perceptual
         --self-weight "$SELF_WEIGHT" ${LOSS_QUANTILE:+--label-loss-quantile "$LOSS_QUANTILE"}
         ${KEEP_FLAGGED:+--label-keep-flagged})

# 1. the pseudo-label pass (resumable: rerun this script after an interruption)
timed pseudo_labels "${COMMON[@]}" --lr "$LR_TEACHER" "${TEACHER[@]}" --labels-only --out "$OUT/stage2_teacher"
cat "$OUT/pseudo_labels/quality.md"
# the label rule chosen on one half of the frames and scored on the other (from the cache only)
python scripts/evidence/label_rule_holdout.py "$OUT/pseudo_labels" --repeats 5 --out "$OUT/label_rule_holdout.md" \
    --out-root "$ROOT"

# 2. fine-tuning on the pseudo-labels (the cache is reused: no refinement)
timed stage2_teacher "${COMMON[@]}" --lr "$LR_TEACHER" "${TEACHER[@]}" --out "$OUT/stage2_teacher"

# 3. direct L_self, the same epochs
timed stage2_direct "${COMMON[@]}" --lr "$LR_DIRECT" --out "$OUT/stage2_direct"

# 4. paired comparisons on the held-out frames
for run in teacher direct; do
    python scripts/evidence/compare_checkpoints.py "$DATA" "$HELDOUT" "$N_HELDOUT" "$STAGE1" \
        "$OUT/stage2_$run/model.pt" "$OUT/heldout_stage1_vs_$run.json" --score-threshold "$SCORE" --out-root "$ROOT"
done
python scripts/evidence/compare_checkpoints.py "$DATA" "$HELDOUT" "$N_HELDOUT" "$OUT/stage2_direct/model.pt" \
    "$OUT/stage2_teacher/model.pt" "$OUT/heldout_direct_vs_teacher.json" --score-threshold "$SCORE" --out-root "$ROOT"
cat "$TIMINGS"
