#!/usr/bin/env bash
# The CPU experiment behind docs/evidence/network/ and docs/network.md (issues 6 and 7): stage-1 training on synthetic
# renders of the LineMOD "can" (obj 5, the mesh shipped in samples/lmo-unlabeled), then self-supervised fine-tuning on
# unlabeled frames of a differently rendered target domain. Run from the repository root with the project's venv.
# OUT (default /tmp/poserefine-evidence) gets the data and the runs; the CSVs and PNGs in docs/evidence/network/ were
# copied from it, and the JSON files there are written by the measurement scripts below, which record the checkpoints
# as $OUT/... (--out-root "$OUT"), as laid out here. Last, teacher_600.sh (issue 18 at reduced scale) under
# $OUT/teacher_600. DRY_RUN=1 prints the commands instead of running them and writes nothing.
set -euo pipefail
OUT=${OUT:-/tmp/poserefine-evidence}
DATA=$OUT/data/can
if [ -n "${DRY_RUN:-}" ]; then
    poserefine() { echo "poserefine $*"; }
    python() { echo "python $*"; }
fi
# LineMOD's camera at 256 x 192 (0.4 x the 640 x 480 intrinsics), tabletop-like views: elevation -10..80 deg, all
# azimuths, in-plane +-45 deg, 0.5-1.0 m.
SYNTH=(poserefine synth --dataset samples/lmo-unlabeled --objects 5 --out "$DATA" --width 256 --height 192
       --K 228.9646,229.4282,130.1044,96.8196 --distance 0.5,1.0 --inplane -45,45 --workers 2)
# source domain: default shading, 3-4 instances per image (more ROIs per CPU second); held-out source renders
"${SYNTH[@]}" --n-images 2000 --seed 10 --light default --objects-per-image 3,4 --split train_multi
"${SYNTH[@]}" --n-images 100 --seed 3 --light default --split val_default
# target domain: harsh specular lighting with colour jitter, Kinect-like depth noise; unlabeled train + held-out test
"${SYNTH[@]}" --n-images 300 --seed 1 --light harsh --depth-noise kinect --split train_target
"${SYNTH[@]}" --n-images 100 --seed 2 --light harsh --depth-noise kinect --split test_target

export OMP_NUM_THREADS=2
# stage 1 (at most 60 min on 2 CPU cores): random ResNet-18 (no ImageNet weights here), so no frozen stages
poserefine train "$DATA" --split train_multi --val-split val_default --objects 5 --backbone resnet18 \
    --freeze-stages 0 --batch-size 4 --branch-channels 64 --roi-size 16 --lr 3e-4 --epochs 5 --max-val-images 100 \
    --out "$OUT/stage1"
# held-out numbers of the trained and of an untrained network (same config, random init)
python scripts/evidence/eval_stage1.py "$DATA" 5 "$OUT/stage1/model.pt" val_default test_target

# stage 2: fine-tune on the 300 unlabeled target frames (no label read), evaluated on the 100 held-out target frames
# before training and after every epoch. No AlexNet weights can be downloaded here, so the perceptual term is off.
# (These runs predate --geom-extent: `--geom-extent none` gives what they ran.)
poserefine finetune "$DATA" --split train_target --model "$OUT/stage1/model.pt" --eval-split test_target --epochs 4 \
    --max-eval-images 100 --disable perceptual --score-threshold 0.05 --geom-extent none --out "$OUT/stage2"

# The same two stages on a narrower set of views (elevation 20..50 deg, azimuth 0..90 deg, in-plane +-15 deg,
# 0.6-0.9 m), where a CPU-trained stage-1 network gets most rotations within L_self's basin.
NARROW=(poserefine synth --dataset samples/lmo-unlabeled --objects 5 --out "$DATA" --width 256 --height 192
        --K 228.9646,229.4282,130.1044,96.8196 --distance 0.6,0.9 --elevation 20,50 --azimuth 0,90 --inplane -15,15
        --workers 2)
OMP_NUM_THREADS=1 "${NARROW[@]}" --n-images 100 --seed 21 --light default --split val_narrow
OMP_NUM_THREADS=1 "${NARROW[@]}" --n-images 300 --seed 22 --light harsh --depth-noise kinect --split train_target_narrow
OMP_NUM_THREADS=1 "${NARROW[@]}" --n-images 100 --seed 23 --light harsh --depth-noise kinect --split test_target_narrow
OMP_NUM_THREADS=1 "${NARROW[@]}" --n-images 1500 --seed 20 --light default --objects-per-image 3,4 --split train_narrow
poserefine train "$DATA" --split train_narrow --val-split val_narrow --objects 5 --backbone resnet18 \
    --freeze-stages 0 --batch-size 4 --branch-channels 64 --roi-size 16 --lr 3e-4 --epochs 4 --max-val-images 100 \
    --out "$OUT/stage1_narrow"
poserefine finetune "$DATA" --split train_target_narrow --model "$OUT/stage1_narrow/model.pt" \
    --eval-split test_target_narrow --epochs 4 --max-eval-images 100 --disable perceptual --score-threshold 0.05 \
    --geom-extent none --out "$OUT/stage2_narrow"

# Why stage 2 did not help, measured on the held-out target frames at the stage-1 poses (1 thread, ~2 min each):
# L_self per term at the stage-1 and at the true pose, without and with the geometric extent, and whether each
# term's gradient points towards the truth.
python scripts/evidence/loss_at_gt.py "$DATA" test_target_narrow "$OUT/stage1_narrow/model.pt" 40 none \
    docs/evidence/network/stage2_loss_at_gt_extent_none.json
python scripts/evidence/loss_at_gt.py "$DATA" test_target_narrow "$OUT/stage1_narrow/model.pt" 40 1.0 \
    docs/evidence/network/stage2_loss_at_gt_extent_1.json
python scripts/evidence/descent_directions.py "$DATA" test_target_narrow "$OUT/stage1_narrow/model.pt" 40 \
    docs/evidence/network/stage2_descent_directions.json
# per-frame refinement of the stage-1 poses with the teacher's masks (60 held-out frames, 2 workers, 9 min)
OMP_NUM_THREADS=1 poserefine batch "$DATA" --split test_target_narrow --init-model "$OUT/stage1_narrow/model.pt" \
    --iters 100 --disable perceptual --limit 60 --workers 2 --out "$OUT/refine_narrow"
OMP_NUM_THREADS=1 poserefine batch "$DATA" --split test_target_narrow --init-model "$OUT/stage1_narrow/model.pt" \
    --iters 100 --disable perceptual --limit 60 --workers 1 --geom-extent 1 --out "$OUT/refine_narrow_extent"

# the 300-frame network of above on the 300 frames it trained on (their labels read only here); the 300-frame run
# again with the geometric extent (the default now; stopped by hand after epoch 2)
python scripts/evidence/compare_checkpoints.py "$DATA" train_target_narrow 300 "$OUT/stage1_narrow/model.pt" \
    "$OUT/stage2_narrow/model.pt" docs/evidence/network/stage2_narrow_300_trainframes.json --out-root "$OUT"
poserefine finetune "$DATA" --split train_target_narrow --model "$OUT/stage1_narrow/model.pt" \
    --eval-split test_target_narrow --epochs 4 --max-eval-images 100 --disable perceptual --score-threshold 0.05 \
    --out "$OUT/stage2_narrow_extent"

# Stage 2 that works: 2400 unlabeled target frames (8x more, so the network cannot fit each frame's error), the
# geometric extent (default 1 diameter), lr 3e-5; 2 epochs = 1600 steps of 3 frames (63 min beside other runs).
OMP_NUM_THREADS=1 "${NARROW[@]}" --n-images 2400 --seed 24 --light harsh --depth-noise kinect \
    --split train_target_narrow_2400
OMP_NUM_THREADS=1 "${NARROW[@]}" --n-images 500 --seed 25 --light harsh --depth-noise kinect --split test_target_narrow_500
OMP_NUM_THREADS=1 poserefine finetune "$DATA" --split train_target_narrow_2400 --model "$OUT/stage1_narrow/model.pt" \
    --eval-split test_target_narrow --epochs 2 --max-eval-images 100 --disable perceptual --score-threshold 0.05 \
    --lr 3e-5 --out "$OUT/stage2_narrow_2400"
# the same with the paper's lr 1e-4, and with only the ROI branches learning (both worse at epoch 1; stopped by hand
# after that evaluation to give the CPU to the run above)
OMP_NUM_THREADS=1 poserefine finetune "$DATA" --split train_target_narrow_2400 --model "$OUT/stage1_narrow/model.pt" \
    --eval-split test_target_narrow --epochs 2 --max-eval-images 100 --disable perceptual --score-threshold 0.05 \
    --out "$OUT/stage2_narrow_2400_lr1e-4"
OMP_NUM_THREADS=1 poserefine finetune "$DATA" --split train_target_narrow_2400 --model "$OUT/stage1_narrow/model.pt" \
    --eval-split test_target_narrow --epochs 2 --max-eval-images 100 --disable perceptual --score-threshold 0.05 \
    --train branches --out "$OUT/stage2_narrow_2400_branches"
# paired check on 500 further held-out frames, and on 300 of the frames it trained on (their labels used only here)
python scripts/evidence/compare_checkpoints.py "$DATA" test_target_narrow_500 500 "$OUT/stage1_narrow/model.pt" \
    "$OUT/stage2_narrow_2400/model.pt" docs/evidence/network/stage2_narrow_2400_heldout500.json --out-root "$OUT"
python scripts/evidence/compare_checkpoints.py "$DATA" train_target_narrow_2400 300 "$OUT/stage1_narrow/model.pt" \
    "$OUT/stage2_narrow_2400/model.pt" docs/evidence/network/stage2_narrow_2400_trainframes300.json --out-root "$OUT"

# Issue 18 at reduced scale (docs/evidence/network/teacher_600/): 600 unlabeled and 200 held-out frames, under
# $OUT/teacher_600
OUT=$OUT bash scripts/evidence/teacher_600.sh
