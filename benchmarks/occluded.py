"""Occluded objects whose visible mask comes from a depth test: where does the refiner end, against ICP?

Cases on the sample's frame (samples/ycbv-real scene 1 image 1), each refined from the ground truth and from
``--starts - 1`` seeded starts 1-2 deg / 2-5 mm off it (z weighted x2), by the refiner at its defaults (4 starts
derived from each, the lowest loss wins) and from each start alone (``hypotheses=1``), and by Open3D point-to-plane
ICP (``poserefine.refine.icp``) from the same starts with the same M^P:

- ``mug/given``: the mug (14), a fifth of it hidden by the foam brick, with the sample's ``mask_visib``;
- ``mug/bop``: the same with M^P by the BOP visibility rule (:func:`bop_visible_mask`);
- ``box/exact``, ``box/bop``: the gelatin box (8) behind a painted occluder: a plain green slab ``--gap`` in front
  of the nearest point of the box it hides, over the right part of it, painted into copies of the frame's RGB and
  depth, with the depth at its edge damaged as the real sensor's is at the mug's edge behind the brick
  (:func:`paint_occluder`); M^P the box's render at the truth outside the slab (``exact``), or by the BOP rule
  against the painted depth.

BOP visibility rule (``poserefine.eval.bop19``, as bop_toolkit's ``visib_mode="bop19"``, delta 15 mm): visible
where the object is rendered at the truth and its distance is not behind the sensor's by more than delta, or the
sensor depth is missing; front-most among the frame's objects (where renders overlap, the nearer one owns the pixel).

Prints per case, start and method the distance from the truth (deg / mm) and from where ICP from the same start
ends, then per case the medians, after a census of the rendered pixels outside M^P at the truth (which ones the
occlusion test leaves out). The switches measure candidate causes one at a time (``--help``). The default gap,
10 mm, is closer than the tolerance of the occlusion test before issue 31 (a tenth of the diameter, 11 mm for this
box; ``--tolerance diameter``): the slab's pixels then counted as L_mask negatives and the refiner ended 1.0-1.1 mm
from ICP's pose where it ends 0.6-0.7 mm away behind a slab 20 mm or more in front (docs/results.md).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/occluded.py [--cases mug/given,mug/bop,box/exact,box/bop]
        [--starts 4] [--hypotheses 4,1] [--gap 0.01] [--edge 3] [--grow 0] [--mask-weight 1] [--geom-weight 100]
        [--tolerance default|diameter|METRES] [--sharp-occlusion-edge] [--census] [--objective unbiased]

Distances in mm and degrees; poses model-to-camera, metres, OpenCV camera (x right, y down, z forward).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from scipy.ndimage import distance_transform_edt

from poserefine import BopDataset, LossWeights, RefineConfig, Refiner
from poserefine.eval.bop19 import VSD_DELTA, distance_image, visible_mask
from poserefine.eval.metrics import rotation_error_deg, translation_error
from poserefine.geometry.pose import Pose, perturb_pose
from poserefine.io.frame import Frame
from poserefine.refine.icp import icp_refine
from poserefine.render import DEFAULT_BAND, DIBR_SIGMA_PX2, render
from poserefine.render.mesh_data import cached_render_mesh

from objectives import CANDIDATES  # benchmarks/objectives.py

SAMPLE = Path(__file__).resolve().parents[1] / "samples" / "ycbv-real"
CASES = ("mug/given", "mug/bop", "box/exact", "box/bop")
# the damaged depth at an occluding edge, measured where the brick hides the mug in this frame (1-3 px either side
# of the brick's silhouette at the truth: 35-50 % of pixels without depth, 20-25 % of the mug's showing the brick)
MISSING, BLEED = 0.4, 0.25
# the mug's body is a surface of revolution about the model's z axis through (-11.9, 0, 0) mm (its handle at +x; the
# centre of the vertices with |y| > 40 mm), which its depth hardly constrains a turn about: for it the distances
# are also given as the axis's tilt and its body centre's offset
MUG_AXIS, MUG_CENTRE = np.array([0.0, 0.0, 1.0]), np.array([-0.0119, 0.0, 0.0])


def render_depth(mesh, pose: Pose, K: np.ndarray, width: int, height: int) -> np.ndarray:
    """``(H, W)`` depth (z, metres, 0 = background) of ``mesh`` at ``pose`` (model-to-camera, metres)."""
    out = render(cached_render_mesh(mesh, torch.device("cpu")), torch.as_tensor(pose.R, dtype=torch.float32)[None],
                 torch.as_tensor(pose.t, dtype=torch.float32)[None], torch.as_tensor(K, dtype=torch.float32),
                 width, height)
    return torch.where(out.hard_mask[0], out.depth[0], torch.zeros_like(out.depth[0])).numpy()


def bop_visible_mask(own: np.ndarray, others: list[np.ndarray], depth: np.ndarray, K: np.ndarray,
                     delta: float = VSD_DELTA) -> np.ndarray:
    """M^P by the BOP rule: the object's render ``own`` (depth at the truth, 0 = none) visible against the sensor
    ``depth`` within ``delta`` (or where it has none), and front-most among ``others`` (the other objects' renders)."""
    visible = visible_mask(distance_image(depth, K), distance_image(own, K), delta)
    for other in others:
        visible &= ~((other > 0) & (other < own))
    return visible


def paint_occluder(frame: Frame, own: np.ndarray, gap: float, edge: int, seed: int = 0
                   ) -> tuple[Frame, np.ndarray]:
    """A copy of ``frame`` with a green slab over the right 45 % and top 80 % of the object's render ``own``, ``gap``
    metres in front of the nearest point it hides, and the slab's footprint as depth (0 elsewhere).

    Within ``edge`` px of the slab's outline the depth is damaged as at the real occluding edge (seeded): a
    fraction :data:`MISSING` of the pixels either side has none, and :data:`BLEED` of the object's pixels within
    2 px show the slab's depth (the BOP rule cuts those from M^P).
    """
    ys, xs = np.nonzero(own > 0)
    slab = np.zeros(own.shape, bool)
    slab[ys.min() - 10:int(np.percentile(ys, 80)), int(np.percentile(xs, 55)):xs.max() + 15] = True
    z = float(own[slab & (own > 0)].min()) - gap
    depth, rgb = frame.depth.copy(), frame.rgb.copy()
    depth[slab], rgb[slab] = z, (40, 160, 60)
    if edge > 0:
        outside, inside = distance_transform_edt(~slab), distance_transform_edt(slab)
        u = np.random.default_rng(seed).random(own.shape)
        near_out, near_in = (outside > 0) & (outside <= edge), slab & (inside <= edge)
        depth[near_out & (outside <= 2) & (u < BLEED)] = z
        depth[(near_out | near_in) & (u >= BLEED) & (u < BLEED + MISSING)] = 0.0
    return Frame(rgb, frame.K, depth), np.where(slab, z, 0.0).astype(np.float32)


def grow_at_occlusion(mask: np.ndarray, own: np.ndarray, others: list[np.ndarray], px: int) -> np.ndarray:
    """``mask`` with the object's front-most rendered pixels within ``px`` of another object's render added (those
    the depth test cut at the occluding boundary)."""
    if px <= 0:
        return mask
    occluder = np.zeros(mask.shape, bool)
    for other in others:
        occluder |= other > 0
    front = own > 0
    for other in others:
        front &= ~((other > 0) & (other < own))
    return mask | (front & (distance_transform_edt(~occluder) <= px))


def build_cases(ds: BopDataset, names: list[str], gap: float, edge: int, grow: int) -> dict:
    """name -> (frame, obj_id, M^P, the object's depth rendered at the truth) for the cases asked for."""
    frame = ds.load_frame(1, 1)
    insts = {i.obj_id: i for i in ds.instances(1, 1)}
    depths = {o: render_depth(ds.mesh(o), i.pose, frame.K, frame.width, frame.height) for o, i in insts.items()}
    others = {o: [d for p, d in depths.items() if p != o] for o in depths}
    painted, slab = paint_occluder(frame, depths[8], gap, edge)
    out = {}
    for name in names:
        obj = 14 if name.startswith("mug") else 8
        f = frame if obj == 14 else painted
        occluders = others[obj] + ([] if obj == 14 else [slab])
        if name == "mug/given":
            mask = ds.load_mask_visib(insts[14])
        elif name == "box/exact":
            mask = (depths[8] > 0) & ~(slab > 0)
        else:
            mask = bop_visible_mask(depths[obj], occluders, f.depth, f.K)
        out[name] = (f, obj, grow_at_occlusion(mask, depths[obj], occluders, grow), depths[obj])
    return out


def sharpen_occlusion_edges() -> None:
    """Candidate: L_mask's soft target 0 (M^P's edge unblurred) where M^P's edge is an occlusion edge: outside M^P,
    the sensor nearer than M^P's nearest pixel with depth by more than the window's occlusion tolerance.

    A measurement switch, not the library's: ``SelfLoss.prepare`` is wrapped for the rest of the process.
    """
    from poserefine.losses import SelfLoss

    prepare = SelfLoss.prepare

    def wrapped(self, sensor_rgb, target_mask, sensor_depth, *args, **kwargs):
        cache = prepare(self, sensor_rgb, target_mask, sensor_depth, *args, **kwargs)
        soft, tol = cache["mask"], cache.occlusion_tolerance
        if soft is None or sensor_depth is None or tol is None:
            return cache
        for k in range(len(soft)):
            depth, inside = sensor_depth[k].numpy(), target_mask[k].numpy() > 0.5
            _, (rows, cols) = distance_transform_edt(~(inside & (depth > 0)), return_indices=True)
            edge = ~inside & (depth > 0) & (depth < depth[rows, cols] - tol)
            soft[k][torch.from_numpy(edge)] = 0.0
        return cache

    SelfLoss.prepare = wrapped


def distance(a: Pose, b: Pose, axis: bool = False) -> tuple[float, float]:
    """(degrees, mm) between two poses; with ``axis``, between the mug's axes and body centres (:data:`MUG_AXIS`)."""
    if not axis:
        return rotation_error_deg(a.R, b.R), 1e3 * translation_error(a.t, b.t)
    cos = float(np.clip((a.R @ MUG_AXIS) @ (b.R @ MUG_AXIS), -1.0, 1.0))
    offset = a.R @ MUG_CENTRE + a.t - b.R @ MUG_CENTRE - b.t
    return float(np.degrees(np.arccos(cos))), 1e3 * float(np.linalg.norm(offset))


def _errors(pose: Pose, gt: Pose, icp: Pose, axis: bool) -> np.ndarray:
    """deg, mm from the truth, then from ICP's pose; with ``axis`` the same four of the mug's axis after them."""
    out = [*distance(pose, gt), *distance(pose, icp)]
    return np.array(out + ([*distance(pose, gt, True), *distance(pose, icp, True)] if axis else []))


def _line(e: np.ndarray) -> str:
    text = f"{e[0]:5.2f} deg {e[1]:5.2f} mm from the truth, {e[2]:5.2f} deg {e[3]:5.2f} mm from ICP's"
    return text + (f" (axis {e[4]:4.2f} deg {e[5]:4.2f} mm, {e[6]:4.2f} deg {e[7]:4.2f} mm)" if len(e) > 4 else "")


def census(name: str, frame: Frame, mask: np.ndarray, own: np.ndarray, tolerance: float) -> None:
    """Print what the occlusion test makes, at the truth, of the pixels outside M^P (full frame): the rendered ones
    (against the rendered depth), and those of the silhouette's soft band beyond the render (against the nearest
    rendered point; within the renderer's band, ``DEFAULT_BAND`` x sqrt(sigma) = 11.5 window px, here about as many
    image px), where L_mask's gradient is."""
    outside, depth = (own > 0) & ~mask, frame.depth
    hidden = outside & (depth > 0) & (depth < own - tolerance)
    nearer = outside & (depth > 0) & ~hidden & (depth < own)
    print(f"{name:10s} at the truth {int(outside.sum())} rendered px outside M^P: {int(hidden.sum())} left out as "
          f"hidden (sensor > {1e3 * tolerance:g} mm in front), {int(nearer.sum())} negatives with the sensor nearer "
          f"by less, {int((outside & (depth == 0)).sum())} negatives without depth, "
          f"{int((outside & (depth >= own)).sum())} with the sensor behind", flush=True)
    nearest = float(own[own > 0].min())
    band = (own == 0) & ~mask & (distance_transform_edt(own == 0) <= DEFAULT_BAND * np.sqrt(DIBR_SIGMA_PX2))
    hidden = band & (depth > 0) & (depth < nearest - tolerance)
    print(f"{name:10s} at the truth {int(band.sum())} px of the soft band outside M^P: {int(hidden.sum())} left out, "
          f"{int((band & (depth > 0) & ~hidden & (depth < nearest)).sum())} negatives with the sensor nearer than the "
          f"nearest rendered point by less, {int((band & (depth == 0)).sum())} without depth, "
          f"{int((band & (depth >= nearest)).sum())} behind", flush=True)


def run_case(name: str, case, ds: BopDataset, refiners: dict[str, Refiner], n_starts: int) -> None:
    """Refine and ICP every start of one case; print each result and the medians."""
    frame, obj, mask, own = case
    gt = next(i.pose for i in ds.instances(1, 1) if i.obj_id == obj)
    mesh = ds.mesh(obj)
    tolerance = next(iter(refiners.values())).config.objective_in_effect.occlusion_tolerance(mesh.diameter)
    census(name, frame, mask, own, tolerance)
    starts = [gt] + [perturb_pose(gt, np.random.default_rng(3000 + s), (1.0, 2.0), (0.002, 0.005))
                     for s in range(n_starts - 1)]
    icp = [icp_refine(frame, mesh, s, mask) for s in starts]
    rows = {"icp": [_errors(p, gt, p, obj == 14) for p in icp]}
    for label, refiner in refiners.items():
        rows[label] = []
        for k, start in enumerate(starts):
            t0 = time.perf_counter()
            pose = refiner.refine(frame, mesh, start, mask=mask).pose
            rows[label].append(_errors(pose, gt, icp[k], obj == 14))
            d = 1e3 * (pose.t - icp[k].t)
            print(f"{name:10s} {label:4s} start {k} ({'truth' if k == 0 else 'off'}): {_line(rows[label][-1])}; "
                  f"t - t_icp {d[0]:+.1f} {d[1]:+.1f} {d[2]:+.1f} mm [{time.perf_counter() - t0:.1f} s]", flush=True)
    for label, r in rows.items():
        a = np.array(r)
        print(f"{name:10s} {label:4s} M^P {int(mask.sum()):5d} px; at the truth: {_line(a[0])}", flush=True)
        print(f"{name:10s} {label:4s} median of {len(a)} starts:    {_line(np.median(a, 0))}", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default=",".join(CASES), help=f"of {','.join(CASES)}")
    ap.add_argument("--starts", type=int, default=4, help="the truth and this many less one seeded starts")
    ap.add_argument("--hypotheses", default="4,1", help="refiner runs: starts derived from each initial pose")
    ap.add_argument("--gap", type=float, default=0.01,
                    help="slab in front of the nearest point of the box it hides, metres")
    ap.add_argument("--edge", type=int, default=3, help="px of damaged depth either side of the slab's edge")
    ap.add_argument("--grow", type=int, default=0, help="candidate: M^P grown by the object's front-most rendered "
                                                         "pixels within this many px of an occluder")
    ap.add_argument("--mask-weight", type=float, default=1.0, help="candidate: L_mask's weight")
    ap.add_argument("--geom-weight", type=float, default=100.0, help="candidate: L_geom's weight")
    ap.add_argument("--tolerance", default="default", help="candidate: occlusion tolerance, metres ('default': "
                    "the refiner's; 'diameter': a tenth of the object's diameter, at least 1 cm, before issue 31)")
    ap.add_argument("--sharp-occlusion-edge", action="store_true",
                    help="candidate: no soft-target blur where M^P's edge is an occlusion edge")
    ap.add_argument("--census", action="store_true", help="print the census at the truth only (no refinement)")
    ap.add_argument("--objective", default="unbiased", help=f"of {','.join(CANDIDATES)}")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    if args.sharp_occlusion_edge:
        sharpen_occlusion_edges()
    ds = BopDataset(SAMPLE, symmetric_obj_ids=(14, 21))
    cases = build_cases(ds, args.cases.split(","), args.gap, args.edge, args.grow)
    tolerance = {} if args.tolerance == "default" else {
        "occlusion_tolerance": None if args.tolerance == "diameter" else float(args.tolerance)}
    weights = LossWeights(perceptual=0.0, mask=args.mask_weight, geom=args.geom_weight)
    configs = {f"k{h}": RefineConfig(weights=weights, objective=CANDIDATES[args.objective], hypotheses=int(h),
                                     **tolerance) for h in args.hypotheses.split(",")}
    refiners = {label: Refiner(cfg) for label, cfg in configs.items()}
    cfg = next(iter(configs.values()))
    print(f"objective {args.objective}, occlusion tolerance {cfg.occlusion_tolerance or 'diameter'} m, weights mask "
          f"{args.mask_weight:g} geom {args.geom_weight:g}, grow "
          f"{args.grow} px{', sharp occlusion edges' if args.sharp_occlusion_edge else ''}; box: slab "
          f"{1e3 * args.gap:g} mm in front, {args.edge} px damaged edge", flush=True)
    for name, case in cases.items():
        if args.census:
            frame, obj, mask, own = case
            census(name, frame, mask, own, cfg.objective_in_effect.occlusion_tolerance(ds.mesh(obj).diameter))
            continue
        run_case(name, case, ds, refiners, args.starts)
    return 0


if __name__ == "__main__":
    sys.exit(main())
