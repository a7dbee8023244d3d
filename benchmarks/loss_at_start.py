"""Can the loss tell a good start from the refined pose? For starts within 2 deg / 5 mm of the sample's annotation,
L_self (the defaults' full-size window) at the start, at the refined pose and at the annotation, each over six
rendered-point subsample seeds (mean and spread), and whether the refined pose is further from the annotation.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/loss_at_start.py
"""
import warnings, numpy as np, torch
warnings.simplefilter("ignore"); torch.set_num_threads(1)
from poserefine import BopDataset, LossWeights, RefineConfig, Refiner
from poserefine.geometry.pose import perturb_pose
from poserefine.eval.metrics import rotation_error_deg, translation_error
from poserefine.refine.setup import prepare_starts, start_states, build_stages, pose_tensors
from poserefine.refine.window import compare
ds = BopDataset(str(__import__("pathlib").Path(__file__).resolve().parents[1] / "samples" / "ycbv-real"), symmetric_obj_ids=(14, 21)); frame = ds.load_frame(1, 1)
ref = Refiner(RefineConfig(weights=LossWeights(perceptual=0.0)))
for obj in (8, 14, 21):
    inst = next(i for i in ds.instances(1, 1) if i.obj_id == obj); mesh, mask, gt = ds.mesh(obj), ds.load_mask_visib(inst), inst.pose
    for s in range(6):
        start = perturb_pose(gt, np.random.default_rng(2000 + s), (0.0, 2.0), (0.0, 0.005))
        r = ref.refine(frame, mesh, start, mask)
        prep = prepare_starts(frame, mesh, [start], ["x"], mask, "cpu")
        st = start_states(frame, mesh, prep, mask, ref.config)
        loss, _ = ref.losses.for_mesh(mesh)
        win = build_stages(frame, mesh, st, prep.init_masks, loss, ref.losses, ref.config)[0].window
        R, t = pose_tensors([start, r.pose, gt], prep.rmesh.device)
        win3 = win.select([0, 0, 0])  # the one window, once per pose compared
        vals = []
        for seed in range(6):
            with torch.no_grad():
                tot, terms, _ = compare(win3, prep.rmesh, R, t, loss, seed)
            vals.append(tot.numpy())
        v = np.array(vals)
        e = lambda p: (rotation_error_deg(p.R, gt.R), 1e3 * translation_error(p.t, gt.t))
        es, er = e(start), e(r.pose)
        worse = er[0] > es[0] or er[1] > es[1]
        print(f"obj {obj} s{s}: start {es[0]:.2f}d {es[1]:.2f}mm -> refined {er[0]:.2f}d {er[1]:.2f}mm {'WORSE' if worse else 'ok   '}; "
              f"L start {v[:,0].mean():.5f}±{v[:,0].std():.5f} refined {v[:,1].mean():.5f}±{v[:,1].std():.5f} gt {v[:,2].mean():.5f}; "
              f"best_loss {r.best_loss:.5f}; diff/std {(v[:,0]-v[:,1]).mean()/max((v[:,0]-v[:,1]).std(),1e-9):.1f}", flush=True)
