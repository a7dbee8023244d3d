"""Which of the four starts wins, and by how much: per refinement, the winner, its loss against the given start's
(start 0; its loss is in the window it ended in) and every start's loss, status, window and rotation error.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/turned_starts.py mask|large N OBJ_IDS [SEED0]

``mask``: L_mask alone from 0-10 deg / 0-2 cm starts (can the silhouette alone pick a turned start over the given
one?); ``large``: the defaults from 30-60 deg / 4-8 cm (how much lower are the winning turned starts' losses, which
``RefineConfig.turn_margin`` must not stand in the way of?). Seeds SEED0 + 0..N-1 (default 5000).
"""
import sys, warnings, numpy as np, torch
warnings.simplefilter("ignore")
torch.set_num_threads(1)
from poserefine import BopDataset, LossWeights, RefineConfig, Refiner, GroundTruth
from poserefine.geometry.pose import perturb_pose
from poserefine.eval.metrics import rotation_error_deg
ds = BopDataset(str(__import__("pathlib").Path(__file__).resolve().parents[1] / "samples" / "ycbv-real"), symmetric_obj_ids=(14, 21))
frame = ds.load_frame(1, 1)
case, n = sys.argv[1], int(sys.argv[2])
objs = [int(o) for o in sys.argv[3].split(",")]
if case == "mask":
    cfg, level = RefineConfig(weights=LossWeights().only("mask"), hypotheses=4), ((0, 10), (0.0, 0.02))
else:
    cfg, level = RefineConfig(weights=LossWeights(perceptual=0.0), hypotheses=4), ((30, 60), (0.04, 0.08))
ref = Refiner(cfg)
for obj in objs:
    inst = next(i for i in ds.instances(1, 1) if i.obj_id == obj)
    mesh, mask = ds.mesh(obj), ds.load_mask_visib(inst)
    for s in range(n):
        init = perturb_pose(inst.pose, np.random.default_rng(int(sys.argv[4]) + s if len(sys.argv) > 4 else 5000 + s), *level)
        r = ref.refine(frame, mesh, init, mask)
        hs = r.hypotheses
        win = next(k for k, h in enumerate(hs) if h.end is r.pose)
        errs = [rotation_error_deg(h.end.R, inst.pose.R) for h in hs]
        l0 = hs[0].loss if hs[0].status != "pruned" else float("nan")
        ranked = sorted(((h.loss, k, h.status, h.stage) for k, h in enumerate(hs)))
        print(f"obj {obj} seed {s}: init {rotation_error_deg(init.R, inst.pose.R):5.1f} deg; winner {win} err {errs[win]:6.1f} deg; "
              f"start0 {hs[0].status}/{hs[0].stage} loss {hs[0].loss:.4f} err {errs[0]:6.1f}; winner loss {hs[win].loss:.4f} "
              f"ratio {hs[win].loss / hs[0].loss if hs[0].loss else float('nan'):.3f}; all " +
              " ".join(f"[{k}:{l:.4f} {st[:4]} {sg[0]} {errs[k]:.0f}]" for l, k, st, sg in ranked), flush=True)
