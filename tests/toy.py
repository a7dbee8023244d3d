"""A procedural pose dataset (a colour cube rendered at random poses) with the interface of
``poserefine.data.datasets.PoseDataset``, for tests and smoke runs that must not depend on files.

Poses are model-to-camera, metres, OpenCV camera.
"""

from __future__ import annotations

import numpy as np
import torch

from poserefine.geometry import look_at_rotation
from poserefine.io.mesh import Mesh

__all__ = ["ToyPoseDataset", "cube_mesh"]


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
