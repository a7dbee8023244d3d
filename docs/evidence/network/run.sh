#!/usr/bin/env bash
# The CPU experiment behind docs/evidence/network (issues 6 and 7): stage-1 training on synthetic renders of the
# LineMOD "can" (obj 5, the mesh shipped in samples/lmo-unlabeled), then self-supervised fine-tuning on unlabeled
# frames of a differently rendered target domain. Run from the repository root with the project's venv.
# OUT (default /tmp/poserefine-evidence) gets the data and the runs; the CSVs and PNGs here were copied from it.
set -euo pipefail
OUT=${OUT:-/tmp/poserefine-evidence}
DATA=$OUT/data/can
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
python docs/evidence/network/eval_stage1.py "$DATA" 5 "$OUT/stage1/model.pt" val_default test_target

# stage 2: fine-tune on the 300 unlabeled target frames (no label read), evaluated on the 100 held-out target frames
# before training and after every epoch. No AlexNet weights can be downloaded here, so the perceptual term is off.
poserefine finetune "$DATA" --split train_target --model "$OUT/stage1/model.pt" --eval-split test_target --epochs 4 \
    --max-eval-images 100 --disable perceptual --score-threshold 0.05 --out "$OUT/stage2"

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
    --out "$OUT/stage2_narrow"
