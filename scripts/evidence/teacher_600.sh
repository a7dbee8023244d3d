#!/usr/bin/env bash
# Issue 18 at reduced scale: every file of docs/evidence/network/teacher_600/ (docs/results.md, "Stage 2 from the
# refiner's poses (pseudo-labels), against direct L_self, at reduced scale"). Run from the repository root with the
# project's venv on PATH; run.sh calls it last, with its OUT.
#
# Everything goes under $OUT/teacher_600 (OUT: run.sh's, default /tmp/poserefine-evidence), and the committed files
# name their inputs that way ($OUT/teacher_600/..., recorded with --out-root "$OUT"). The runs of 2026-12-16 were made
# step by step with these options under /tmp/ev18, which the files recorded until issue 27
# (scripts/evidence/recorded_paths.py maps /tmp/ev18/ to $OUT/teacher_600/); this script lays the same steps out in one
# place and has not been run end to end here (about 3 h of the 2-core CPU: timings.txt, plus 2 x 16 min of stage 1).
# DRY_RUN=1 prints the commands instead of running them and writes nothing (tests/test_evidence_scripts.py reads them).
#
#   1. the narrow views (as run.sh's), 600 unlabeled and 200 held-out target frames; stage 1 for 2 epochs;
#   2. the pseudo-label pass alone, and the label rule cross-validated on its cache (four criteria);
#   3. fine-tuning on the pseudo-labels with the strict rule, with keep-flagged q 0.5 (2 and 6 epochs) and q 0.8
#      (6 and 12 epochs), and direct L_self; the 50 first held-out frames give the per-epoch curves;
#   4. the 11 paired comparisons on the 200 held-out frames, written straight into DEST, and their correction for
#      multiple comparisons (multiple_comparisons.md);
#   5. the runs' epochs.csv / curves.png, the quality tables and the timings copied into DEST.
set -euo pipefail

OUT=${OUT:-/tmp/poserefine-evidence}
RUN=$OUT/teacher_600
DATA=$RUN/data/can
T=$RUN/teacher
DEST=${DEST:-docs/evidence/network/teacher_600}
SCORE=0.05
TIMINGS=$T/timings.txt

if [ -n "${DRY_RUN:-}" ]; then
    poserefine() { echo "poserefine $*"; }
    python() { echo "python $*"; }
    timed() { shift; "$@"; }
    copy() { echo "copy $*"; }
    join_reports() { echo "join_reports $*"; }
else
    mkdir -p "$T" "$DEST"
    timed() {  # timed NAME COMMAND...: run COMMAND, append its wall and CPU seconds to TIMINGS
        local name=$1
        shift
        local TIMEFORMAT="$name: %R s wall, %U s user, %S s sys"
        { time "$@" 2>&3; } 3>&2 2>>"$TIMINGS"
    }
    copy() { cp "$1" "$2"; }
    join_reports() {  # join_reports DEST REPORT...: the reports one after the other, under one comment
        local dest=$1
        shift
        { echo "<!-- four runs of scripts/evidence/label_rule_holdout.py on the cache of the 600-frame pass" \
               "(reads only the cache: about 5-20 s of CPU each); each section starts with its command -->"
          for f in "$@"; do echo; cat "$f"; done; } >"$dest"
    }
fi

# 1. data: the narrow views of run.sh, with 600 unlabeled (seed 24) and 200 held-out (seed 25) target frames
NARROW=(poserefine synth --dataset samples/lmo-unlabeled --objects 5 --out "$DATA" --width 256 --height 192
        --K 228.9646,229.4282,130.1044,96.8196 --distance 0.6,0.9 --elevation 20,50 --azimuth 0,90 --inplane -15,15
        --workers 2)
OMP_NUM_THREADS=1 "${NARROW[@]}" --n-images 100 --seed 21 --light default --split val_narrow
OMP_NUM_THREADS=1 "${NARROW[@]}" --n-images 1500 --seed 20 --light default --objects-per-image 3,4 --split train_narrow
OMP_NUM_THREADS=1 "${NARROW[@]}" --n-images 600 --seed 24 --light harsh --depth-noise kinect \
    --split train_target_narrow_600
OMP_NUM_THREADS=1 "${NARROW[@]}" --n-images 200 --seed 25 --light harsh --depth-noise kinect \
    --split test_target_narrow_200
# stage 1 as run.sh's, for 2 epochs instead of 4
OMP_NUM_THREADS=2 poserefine train "$DATA" --split train_narrow --val-split val_narrow --objects 5 --backbone resnet18 \
    --freeze-stages 0 --batch-size 4 --branch-channels 64 --roi-size 16 --lr 3e-4 --epochs 2 --max-val-images 100 \
    --out "$RUN/stage1_narrow"
STAGE1=$RUN/stage1_narrow/model.pt

export OMP_NUM_THREADS=1
# the options of scripts/evidence/teacher.sh at this scale (perceptual term off: no AlexNet weights here)
COMMON=(poserefine finetune "$DATA" --split train_target_narrow_600 --model "$STAGE1"
        --eval-split test_target_narrow_200 --max-eval-images 50 --batch-size 3 --score-threshold "$SCORE"
        --disable perceptual)
TEACHER=(--teacher refine --pseudo-labels "$T/pseudo_labels" --refine-workers 2 --refine-iters 200
         --refine-hypotheses 4 --refine-disable perceptual --self-weight 0 --lr 1e-4)

# 2. the pseudo-label pass (resumable), and the label rule chosen on one half of the frames, scored on the other
timed timings_pass "${COMMON[@]}" --epochs 2 "${TEACHER[@]}" --labels-only --out "$T/stage2_teacher"
copy "$T/pseudo_labels/summary.md" "$DEST/pass_summary.md"
python scripts/evidence/label_rule_holdout.py "$T/pseudo_labels" --repeats 5 --min-precision 0.9 \
    --out "$RUN/holdout/lib_0.9.md" --out-root "$OUT"
python scripts/evidence/label_rule_holdout.py "$T/pseudo_labels" --repeats 5 --min-precision 0.95 \
    --out "$RUN/holdout/lib_0.95.md" --out-root "$OUT"
python scripts/evidence/label_rule_holdout.py "$T/pseudo_labels" --repeats 5 --min-precision 0.9 \
    --relative-geom 1,1.5,2,3 --out "$RUN/holdout/rel_0.9.md" --out-root "$OUT"
python scripts/evidence/label_rule_holdout.py "$T/pseudo_labels" --repeats 5 --min-precision 0.95 \
    --relative-geom 1,1.5,2,3 --out "$RUN/holdout/rel_0.95.md" --out-root "$OUT"
join_reports "$DEST/label_rule_holdout.md" "$RUN"/holdout/{lib_0.9,lib_0.95,rel_0.9,rel_0.95}.md

# 3. fine-tuning (the cache is reused: no refinement); each rule rewrites the cache's quality table
timed timings_teacher "${COMMON[@]}" --epochs 2 "${TEACHER[@]}" --out "$T/stage2_teacher"
copy "$T/pseudo_labels/quality.md" "$DEST/quality_strict_rule.md"
timed timings_direct "${COMMON[@]}" --epochs 2 --lr 3e-5 --out "$T/stage2_direct"
timed timings_teacher_q50 "${COMMON[@]}" --epochs 2 "${TEACHER[@]}" --label-keep-flagged --label-loss-quantile 0.5 \
    --out "$T/stage2_teacher_q50"
copy "$T/pseudo_labels/quality.md" "$DEST/quality_keep_flagged_q50.md"
timed timings_teacher_q50_e6 "${COMMON[@]}" --epochs 6 "${TEACHER[@]}" --label-keep-flagged --label-loss-quantile 0.5 \
    --out "$T/stage2_teacher_q50_e6"
timed timings_teacher_q80_e6 "${COMMON[@]}" --epochs 6 "${TEACHER[@]}" --label-keep-flagged --label-loss-quantile 0.8 \
    --out "$T/stage2_teacher_q80_e6"
copy "$T/pseudo_labels/quality.md" "$DEST/quality_keep_flagged_q80.md"
timed timings_teacher_q80_e12 "${COMMON[@]}" --epochs 12 "${TEACHER[@]}" --label-keep-flagged \
    --label-loss-quantile 0.8 --out "$T/stage2_teacher_q80_e12"

# 4. the paired comparisons on the 200 held-out frames, then their correction for the comparisons made
compare() {  # compare BEFORE AFTER NAME
    python scripts/evidence/compare_checkpoints.py "$DATA" test_target_narrow_200 200 "$1/model.pt" "$2/model.pt" \
        "$DEST/heldout_$3.json" --score-threshold "$SCORE" --out-root "$OUT"
}
S1=$RUN/stage1_narrow
compare "$S1" "$T/stage2_direct" stage1_vs_direct
compare "$S1" "$T/stage2_teacher" stage1_vs_teacher
compare "$T/stage2_direct" "$T/stage2_teacher" direct_vs_teacher
compare "$S1" "$T/stage2_teacher_q50" stage1_vs_teacher_q50
compare "$S1" "$T/stage2_teacher_q50_e6" stage1_vs_teacher_q50_e6
compare "$T/stage2_direct" "$T/stage2_teacher_q50_e6" direct_vs_teacher_q50_e6
compare "$S1" "$T/stage2_teacher_q80_e6" stage1_vs_teacher_q80_e6
compare "$T/stage2_direct" "$T/stage2_teacher_q80_e6" direct_vs_teacher_q80_e6
compare "$T/stage2_teacher_q50_e6" "$T/stage2_teacher_q80_e6" q50_vs_q80_e6
compare "$S1" "$T/stage2_teacher_q80_e12" stage1_vs_teacher_q80_e12
compare "$T/stage2_teacher_q80_e6" "$T/stage2_teacher_q80_e12" q80_e6_vs_e12
python scripts/evidence/multiple_comparisons.py "$DEST" --out "$DEST/multiple_comparisons.md"

# 5. the runs' files under the names of DEST
copy "$S1/epochs.csv" "$DEST/stage1_narrow_2ep_epochs.csv"
for run in direct teacher teacher_q50 teacher_q50_e6 teacher_q80_e6 teacher_q80_e12; do
    copy "$T/stage2_$run/epochs.csv" "$DEST/stage2_${run}_epochs.csv"
    copy "$T/stage2_$run/curves.png" "$DEST/stage2_${run}_curves.png"
done
copy "$TIMINGS" "$DEST/timings.txt"
