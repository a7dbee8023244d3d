"""Is a good start made worse? Refine the sample's ground-truth poses perturbed by at most 2 deg / 5 mm.

For each sample object, N seeded starts (rotation 0-2 deg about a random axis, translation 0-5 mm, z weighted x2) are
refined together; prints the fraction of runs whose refined rotation and translation errors are both no larger than
the start's, and the median errors before and after.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/good_start.py --n 20 --iters 200 [--objective unbiased] [--icp]
        [--hypotheses 1]

With ``--icp``, Open3D point-to-plane ICP from the same starts is scored the same way: a start closer to the truth
than the depth can tell (or than the annotation is right) gets worse under ICP too.

With ``--frame rendered`` each object is scored on the frame with that object re-rendered at its annotated pose
(colours, depth and M^P from the render, the rest of the frame as it is): there the annotation is exact, so what is
left is the refiner's own harm, apart from the annotation's error against the sensor.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from poserefine import BopDataset, LossWeights, RefineConfig, Refiner
from poserefine.eval.metrics import rotation_error_deg, translation_error
from poserefine.geometry.pose import perturb_pose
from poserefine.io.frame import Frame
from poserefine.refine.icp import icp_refine
from poserefine.render import render_mesh

from objectives import CANDIDATES  # benchmarks/objectives.py

SAMPLE = Path(__file__).resolve().parents[1] / "samples" / "ycbv-real"


def rendered_frame(frame: Frame, mesh, pose) -> tuple[Frame, np.ndarray]:
    """``frame`` with ``mesh`` drawn over it at ``pose`` (its render's colours and depth where it covers the image),
    and that silhouette as M^P."""
    out = render_mesh(mesh, torch.tensor(pose.R, dtype=torch.float32), torch.tensor(pose.t, dtype=torch.float32),
                      torch.tensor(frame.K, dtype=torch.float32), frame.width, frame.height)
    mask = out.hard_mask[0].numpy().astype(bool)
    rgb, depth = frame.rgb.copy(), frame.depth.copy()
    rgb[mask] = (255 * out.rgb[0].permute(1, 2, 0).numpy()[mask]).round().astype(np.uint8)
    depth[mask] = out.depth[0].numpy()[mask]
    return Frame(rgb, frame.K, depth, source=f"{frame.source} (object re-rendered)"), mask


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--iters", type=int, default=200)
    ap.add_argument("--objective", default="unbiased", help=f"of {','.join(CANDIDATES)}")
    ap.add_argument("--icp", action="store_true", help="score ICP from the same starts too")
    ap.add_argument("--hypotheses", type=int, default=1, help="starts per initial pose (the refiner's default is 4)")
    ap.add_argument("--frame", choices=("real", "rendered"), default="real",
                    help="real: the sample frame and its masks; rendered: each object re-rendered at its annotation")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    ds = BopDataset(SAMPLE, symmetric_obj_ids=(14, 21))
    frame = ds.load_frame(1, 1)
    refiner = Refiner(RefineConfig(iters=args.iters, weights=LossWeights(perceptual=0.0), objective=CANDIDATES[args.objective],
                                   hypotheses=args.hypotheses))
    for inst in ds.instances(1, 1):
        gt = inst.pose
        starts = [perturb_pose(gt, np.random.default_rng(2000 + s), (0.0, 2.0), (0.0, 0.005)) for s in range(args.n)]
        mesh, mask = ds.mesh(inst.obj_id), ds.load_mask_visib(inst)
        if args.frame == "rendered":
            frame, mask = rendered_frame(ds.load_frame(1, 1), mesh, gt)
        if args.hypotheses == 1:  # independent starts, one batch
            refined = [r.pose for r in refiner.refine_hypotheses(frame, mesh, starts, mask=mask)]
        else:  # each start with the starts derived from it
            refined = [refiner.refine(frame, mesh, p, mask).pose for p in starts]
        methods = {args.objective: refined}
        if args.icp:
            methods["icp"] = [icp_refine(frame, mesh, p, mask) for p in starts]

        def err(p):
            return rotation_error_deg(p.R, gt.R), 1e3 * translation_error(p.t, gt.t)

        before = np.array([err(p) for p in starts])
        for name, poses in methods.items():
            after = np.array([err(p) for p in poses])
            ok = (after[:, 0] <= before[:, 0]) & (after[:, 1] <= before[:, 1])
            print(f"obj {inst.obj_id:2d} ({name}): not worse in {ok.mean():.0%} of {args.n}; median "
                  f"{np.median(before[:, 0]):.2f} deg / {np.median(before[:, 1]):.2f} mm -> "
                  f"{np.median(after[:, 0]):.2f} deg / {np.median(after[:, 1]):.2f} mm; rotation not worse "
                  f"{(after[:, 0] <= before[:, 0]).mean():.0%}, translation not worse "
                  f"{(after[:, 1] <= before[:, 1]).mean():.0%}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
