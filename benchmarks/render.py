"""Renderer timings on the bundled samples: forward and forward+backward, crop and full image, vs a bare Open3D raycast.

Run: ``python benchmarks/render.py [--runs 20] [--backend auto|open3d|torch] [--aggregate product|nearest]
[--device cpu|cuda]``

For each mesh (the can, the largest sample at 45k faces; the foam brick, 16k; and 5k-face decimated copies) and each
view (a 256 x 256 crop around the object, and the full 640 x 480 image) it prints the median over ``--runs`` runs,
after warm-up, of:

* ``fwd``: :func:`poserefine.render.render` with the pose requiring grad (the forward half of a refinement step);
* ``fwd+bwd``: the same plus ``backward()`` of an L1/L2 loss on rgb, depth and soft mask against a nearby pose;
* ``o3d``: Open3D ``cast_rays`` alone for one ray per window pixel (the scene prebuilt), the floor any
  ray-cast-based visibility pays; and the ratio ``fwd+bwd / o3d``.

``torch.set_num_threads`` is left at its default. The timings are wall-clock: on a machine shared with busy
processes, run with ``OMP_WAIT_POLICY=PASSIVE`` (libgomp's spinning threads otherwise lose their cores and small ops
stall), and read the ``best`` column next to the median.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from poserefine.geometry import project_points, rotvec_to_matrix, square_crop_box, transform_points
from poserefine.io.mesh import Mesh, load_mesh
from poserefine.render import RenderMesh, render, window_camera

REPO = Path(__file__).resolve().parents[1]
LMO = REPO / "samples" / "lmo-unlabeled"
YCBV = REPO / "samples" / "ycbv-real"


def can_view() -> tuple[Mesh, np.ndarray, np.ndarray, np.ndarray]:
    """The LM-O can (obj 5) at its initial pose estimate in the bundled frame."""
    mesh = load_mesh(LMO / "models" / "obj_000005.ply", units="mm")
    K = np.asarray(json.loads((LMO / "test" / "000002" / "scene_camera.json").read_text())["0"]["cam_K"]).reshape(3, 3)
    with open(LMO / "init_poses.csv") as f:
        row = next(r for r in csv.DictReader(f) if int(r["obj_id"]) == 5)
    R = np.array(row["R"].split(), float).reshape(3, 3)
    t = np.array(row["t"].split(), float) / 1000.0
    return mesh, R, t, K


def brick_view() -> tuple[Mesh, np.ndarray, np.ndarray, np.ndarray]:
    """The YCB-V foam brick (obj 21) at its GT pose in the bundled frame."""
    mesh = load_mesh(YCBV / "models" / "obj_000021.ply", units="mm")
    frame = YCBV / "test" / "000001"
    K = np.asarray(json.loads((frame / "scene_camera.json").read_text())["1"]["cam_K"]).reshape(3, 3)
    obj = next(o for o in json.loads((frame / "scene_gt.json").read_text())["1"] if o["obj_id"] == 21)
    return mesh, np.asarray(obj["cam_R_m2c"]).reshape(3, 3), np.asarray(obj["cam_t_m2c"]) / 1000.0, K


def crop_box(rm: RenderMesh, R: torch.Tensor, t: torch.Tensor, K: torch.Tensor) -> tuple[float, float, float, float]:
    xy = project_points(transform_points(R, t, rm.vertices), K)
    lo, hi = xy.min(0).values, xy.max(0).values
    return square_crop_box((float(lo[0]), float(lo[1]), float(hi[0] - lo[0]), float(hi[1] - lo[1])), scale=1.5)


def timings_ms(fn, runs: int, warmup: int = 3) -> list[float]:
    for _ in range(warmup):
        fn()
    sync = torch.cuda.synchronize if torch.cuda.is_available() else (lambda: None)
    times = []
    for _ in range(runs):
        sync()
        t0 = time.perf_counter()
        fn()
        sync()
        times.append(1000.0 * (time.perf_counter() - t0))
    return times


def full_window_rays(R: torch.Tensor, t: torch.Tensor, K: torch.Tensor, width: int, height: int) -> np.ndarray:
    """One model-frame ray per pixel centre of the window (what a plain ray-cast render casts)."""
    vv, uu = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    pix = torch.stack([uu + 0.5, vv + 0.5, torch.ones_like(uu, dtype=torch.float32)], -1).reshape(-1, 3).float()
    d = pix @ torch.linalg.inv(K).T @ R
    o = (-(t @ R)).expand_as(d)
    return torch.cat([o, d], 1).contiguous().numpy()


def bench_case(rm: RenderMesh, R0, t0, K_full, width, height, crop, runs, **render_kw) -> dict:
    K_win, w, h = window_camera(K_full, width, height, crop, 256 if crop is not None else None)
    dev = t0.device
    rv = torch.zeros(3, device=dev, requires_grad=True)
    t = t0.clone().requires_grad_(True)
    with torch.no_grad():
        R_tgt = rotvec_to_matrix(torch.tensor([0.02, -0.01, 0.015], device=dev)) @ R0
        target = render(rm, R_tgt, t0 + torch.tensor([0.003, -0.002, 0.005], device=dev), K_win, w, h, **render_kw)

    def forward():
        return render(rm, rotvec_to_matrix(rv) @ R0, t, K_win, w, h, **render_kw)

    def forward_backward():
        out = forward()
        loss = (
            (out.rgb - target.rgb).abs().mean()
            + (out.depth - target.depth).abs().mean()
            + ((out.soft_mask - target.soft_mask) ** 2).mean()
        )
        loss.backward()
        rv.grad = t.grad = None

    out = forward()
    fwd = statistics.median(timings_ms(forward, runs))
    fwd_bwd = timings_ms(forward_backward, runs)
    import open3d as o3d

    rays = o3d.core.Tensor(full_window_rays(R0.cpu(), t0.cpu(), K_win.cpu().float(), w, h))
    scene = rm.raycaster().scene
    o3d_ms = statistics.median(timings_ms(lambda: scene.cast_rays(rays), runs))
    return dict(
        w=w, h=h, covered=int(out.hard_mask.sum()), fwd=fwd, fwd_bwd=statistics.median(fwd_bwd),
        best=min(fwd_bwd), o3d=o3d_ms,
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--backend", default="auto", choices=["auto", "open3d", "torch"])
    ap.add_argument("--aggregate", default="product", choices=["product", "nearest"])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", type=Path, help="also write the rows here (scripts/gpu_check.sh tabulates CPU beside CUDA)")
    args = ap.parse_args()
    rows = []
    dev = torch.device(args.device)
    policy = os.environ.get("OMP_WAIT_POLICY", "default")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, OMP_WAIT_POLICY {policy}, device {dev}, "
          f"backend {args.backend}, aggregate {args.aggregate}")
    print(f"median of {args.runs} runs after 3 warm-up runs (best: fastest fwd+bwd run); times in ms")
    header = (
        f"{'mesh':<18}{'faces':>7}  {'window':<9}{'covered':>8}{'fwd':>8}{'fwd+bwd':>9}{'best':>7}{'o3d':>7}"
        f"{'ratio':>7}"
    )
    print(header)
    print("-" * len(header))
    for view in (can_view, brick_view):
        mesh, R, t, K = view()
        for m in (mesh, mesh.decimated(5000)):
            rm = RenderMesh.from_mesh(m, device=dev)
            R0 = torch.tensor(R, dtype=torch.float32, device=dev)
            t0 = torch.tensor(t, dtype=torch.float32, device=dev)
            Kt = torch.tensor(K, dtype=torch.float32, device=dev)
            for crop in (crop_box(rm, R0, t0, Kt), None):
                r = bench_case(
                    rm, R0, t0, Kt, 640, 480, crop, args.runs, backend=args.backend, aggregate=args.aggregate
                )
                name = mesh.name.replace(".ply", "") + ("" if m is mesh else "@5k")
                window = f"{r['w']}x{r['h']}"
                print(
                    f"{name:<18}{m.num_faces:>7}  {window:<9}{r['covered']:>8}{r['fwd']:>8.1f}{r['fwd_bwd']:>9.1f}"
                    f"{r['best']:>7.1f}{r['o3d']:>7.1f}{r['fwd_bwd'] / r['o3d']:>7.1f}"
                )
                rows.append({"case": f"render {name} {window}", "device": str(dev), "fwd_ms": r["fwd"],
                             "fwd_bwd_ms": r["fwd_bwd"], "open3d_ms": r["o3d"]})
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
