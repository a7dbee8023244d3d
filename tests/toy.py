"""A procedural pose dataset (a colour cube rendered at random poses) with the interface of
``poserefine.data.datasets.PoseDataset``, for tests and smoke runs that must not depend on files.

Poses are model-to-camera, metres, OpenCV camera.
"""

from __future__ import annotations

import numpy as np
import torch

from poserefine.geometry import look_at_rotation
from poserefine.io.mesh import Mesh

__all__ = ["ToyPoseDataset", "cube_mesh", "synth_brick_split", "GroundTruthTeacher", "tiny_brick_checkpoint"]


def cube_mesh(size: float = 0.06) -> Mesh:
    """A cube of side ``size`` metres whose 6 faces have distinct colours (no symmetry in appearance)."""
    h = size / 2
    colours = [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, 0, 1), (0, 1, 1)]
    quads = [  # outward normal, counter-clockwise seen from outside
        ([h, -h, -h], [h, h, -h], [h, h, h], [h, -h, h]), ([-h, -h, -h], [-h, -h, h], [-h, h, h], [-h, h, -h]),
        ([-h, h, -h], [-h, h, h], [h, h, h], [h, h, -h]), ([-h, -h, -h], [h, -h, -h], [h, -h, h], [-h, -h, h]),
        ([-h, -h, h], [h, -h, h], [h, h, h], [-h, h, h]), ([-h, -h, -h], [-h, h, -h], [h, h, -h], [h, -h, -h]),
    ]
    V, F, C = [], [], []
    for q, c in zip(quads, colours):
        base = len(V)
        V += q
        C += [c] * 4
        F += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
    return Mesh(np.array(V, np.float32), np.array(F, np.int64), vertex_colors=np.array(C, np.float32), name="toy-cube")


class ToyPoseDataset(torch.utils.data.Dataset):
    """``n`` images ``(W, H)`` each showing one cube (obj id ``obj_id``) at a random pose; item ``i`` is a fixed function
    of ``(seed, i)``. Items are dicts as ``PoseDataset``'s (image, K, depth, obj_ids, boxes, masks, R, t, scene_id, im_id).
    """

    def __init__(self, n: int = 8, size: tuple[int, int] = (128, 96), obj_id: int = 1, seed: int = 0,
                 depth_range: tuple[float, float] = (0.35, 0.5)):
        self.n, self.size, self.obj_id, self.seed, self.depth_range = n, size, obj_id, seed, depth_range
        self.mesh = cube_mesh()
        W, H = size
        f = 1.2 * W
        self.K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]], np.float64)
        self._cache: dict[int, dict] = {}

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict:
        if i not in self._cache:
            self._cache[i] = self._make(i)
        return self._cache[i]

    def _make(self, i: int) -> dict:
        from poserefine.render import render_mesh

        rng = np.random.default_rng([self.seed, i])
        W, H = self.size
        z = rng.uniform(*self.depth_range)
        u, v = rng.uniform(0.3 * W, 0.7 * W), rng.uniform(0.3 * H, 0.7 * H)
        t = np.linalg.solve(self.K, [u, v, 1.0]) * z
        # a random rotation: random viewing direction and roll, via look_at_rotation
        fwd = torch.tensor(rng.normal(size=3))
        R = look_at_rotation(fwd[None]).numpy()[0]
        a = rng.uniform(0, 2 * np.pi)
        Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        R = R @ Rz
        out = render_mesh(self.mesh, torch.tensor(R[None]), torch.tensor(t[None]), torch.tensor(self.K), W, H)
        mask = out.hard_mask[0].bool()
        bg = torch.tensor(rng.uniform(0.2, 0.6, size=(3, 1, 1)), dtype=torch.float32)
        noise = torch.tensor(rng.normal(0, 0.05, size=(3, H, W)), dtype=torch.float32)
        img = torch.where(mask[None], out.rgb[0].float(), bg + noise).clamp(0, 1)
        ys, xs = torch.nonzero(mask, as_tuple=True)
        box = torch.tensor([[xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]], dtype=torch.float32)
        return {
            "image": img, "K": torch.tensor(self.K, dtype=torch.float32), "depth": out.depth[0].float() * mask,
            "obj_ids": torch.tensor([self.obj_id]), "boxes": box, "masks": mask[None],
            "R": torch.tensor(R[None], dtype=torch.float32), "t": torch.tensor(t[None], dtype=torch.float32),
            "scene_id": 0, "im_id": i,
        }


def synth_brick_split(root, n_images: int = 4, size: tuple[int, int] = (160, 120), seed: int = 0):
    """A BOP root at ``root`` whose split ``train_synth`` has ``n_images`` renders (2 per scene) of the sample's foam
    brick (obj 21) with ground truth and depth, by ``poserefine.synth``: a tiny on-disk split for the runs that read
    BOP folders. Returns ``root``."""
    from pathlib import Path

    from poserefine.synth.generate import DEFAULT_K, SynthConfig, generate, models_from_paths

    samples = Path(__file__).resolve().parents[1] / "samples" / "ycbv-real"
    K = np.diag([size[0] / 640, size[1] / 480, 1.0]) @ DEFAULT_K
    cfg = SynthConfig(width=size[0], height=size[1], K=tuple(K.reshape(-1)), distance=(0.3, 0.4), images_per_scene=2,
                      seed=seed)
    generate(models_from_paths([samples / "models"], only=[21]), root, n_images, cfg, progress=False)
    return root


class GroundTruthTeacher:
    """Stands in for ``poserefine.runs.initial.predict_initial_poses`` (same arguments and outputs): the teacher's
    detection in frame ``j`` (in frame order) is the first ground-truth instance, its pose moved by
    ``offsets.get(j)`` metres, its M^P the ground-truth visible mask, score 0.9."""

    def __init__(self, offsets: dict[int, tuple[float, float, float]]):
        self.offsets = offsets
        self.calls = 0

    def __call__(self, checkpoint, ds, out_dir, scene_ids=None, obj_ids=None, device="cpu", progress=True):
        from pathlib import Path

        from poserefine.geometry.pose import Pose
        from poserefine.io.bop_files import PoseEstimate, write_mask_pred_info, write_results_csv

        self.calls += 1
        out, estimates, masks = Path(out_dir), [], {}
        for j, ref in enumerate(ds.frames(scene_ids)):
            inst = ds.instances(ref.scene_id, ref.im_id)[0]
            pose = Pose(inst.pose.R, inst.pose.t + np.asarray(self.offsets.get(j, (0.0, 0.0, 0.0))))
            estimates.append(PoseEstimate(ref.scene_id, ref.im_id, inst.obj_id, pose, 0.9, 0.01))
            masks.setdefault(ref.scene_id, {})[ref.im_id] = [(inst.obj_id, 0, 0.9, ds.load_mask_visib(inst))]
        write_results_csv(out / "results.csv", estimates)
        for scene_id, per_image in masks.items():
            write_mask_pred_info(out / "mask_pred" / f"{scene_id:06d}", per_image)
        return out / "results.csv", out / "mask_pred", {"images": len(estimates), "detections": len(estimates)}


def tiny_brick_checkpoint(root, path, size: tuple[int, int] = (160, 120), seed: int = 0):
    """A tiny untrained stage-1 network for the brick of :func:`synth_brick_split`'s ``root`` (input ``size``), saved
    at ``path``; returns ``path``."""
    from poserefine.model import NetworkConfig, ObjectSet, Self6DNet
    from poserefine.model.checkpoint import save_checkpoint

    torch.manual_seed(seed)
    objects = ObjectSet.from_bop(root, [21], split="train_synth", n_points=50)
    cfg = NetworkConfig(obj_ids=[21], diameters=objects.diameters, backbone=18, base_width=8, fpn_channels=16,
                        fused_channels=8, num_levels=3, head_convs=1, roi_size=8, branch_channels=16, pretrained=False,
                        fcos_sizes=(32.0, 64.0), input_size=size)
    net = Self6DNet(cfg)
    net.objects = objects
    return save_checkpoint(path, net, objects)
