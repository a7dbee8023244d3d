"""Pictures of poses: rendered colours blended over the image, silhouette contours and projected 3D boxes.

Colours follow the paper's figures: ground truth blue, initial red, refined green.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from ..geometry import project_points, transform_points
from ..io.files import atomic_write
from ..io.mesh import Mesh
from ..geometry.pose import Pose

__all__ = ["PoseLayer", "COLORS", "draw_pose_overlay", "save_png", "box_edges", "clip_segment"]

COLORS = {"gt": (40, 90, 255), "init": (230, 40, 40), "refined": (30, 200, 60), "pose": (30, 200, 60)}
"""RGB colours of the paper's figures."""

# the 12 edges of Mesh.bbox_corners (corner index bits: x, y, z)
box_edges = [(0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7), (0, 4), (1, 5), (2, 6), (3, 7)]


@dataclass
class PoseLayer:
    """One pose to draw: its label (``gt``, ``init``, ``refined`` or any), pose and RGB colour."""

    label: str
    pose: Pose
    color: tuple[int, int, int] | None = None

    @property
    def rgb(self) -> tuple[int, int, int]:
        return self.color or COLORS.get(self.label, (255, 200, 0))


def _project(mesh_points: np.ndarray, pose: Pose, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates ``(N, 2)`` and camera depths ``(N,)`` of model points."""
    pts = transform_points(torch.from_numpy(pose.R), torch.from_numpy(pose.t), torch.from_numpy(mesh_points).double())
    return project_points(pts, torch.from_numpy(np.asarray(K, np.float64))).numpy(), pts[:, 2].numpy()


def clip_segment(a: np.ndarray, b: np.ndarray, width: int, height: int, margin: float = 8.0
                 ) -> tuple[np.ndarray, np.ndarray] | None:
    """The part of segment ``a``-``b`` (pixels, float) inside the image grown by ``margin`` (Liang-Barsky), or None.

    cv2 draws with 32-bit fixed-point coordinates: a box projected far off the image (a mesh in the wrong units)
    overflows them, so every segment is clipped first.
    """
    lo, hi = np.array([-margin, -margin]), np.array([width + margin, height + margin])
    d = b - a
    t0, t1 = 0.0, 1.0
    for k in range(2):
        for p, q in ((-d[k], a[k] - lo[k]), (d[k], hi[k] - a[k])):
            if p == 0:
                if q < 0:
                    return None
                continue
            r = q / p
            if p < 0:
                t0 = max(t0, r)
            else:
                t1 = min(t1, r)
            if t0 > t1:
                return None
    return a + t0 * d, a + t1 * d


def draw_pose_overlay(
    image: np.ndarray,
    mesh: Mesh,
    K: np.ndarray,
    layers: list[PoseLayer],
    blend_label: str | None = None,
    alpha: float = 0.55,
    thickness: int = 2,
    device: str = "cpu",
) -> np.ndarray:
    """Draw poses over an RGB image.

    Args:
        image: ``(H, W, 3)`` uint8 RGB.
        mesh: the object model (metres).
        K: ``(3, 3)`` intrinsics of ``image``.
        layers: poses to draw; each gets its silhouette contour and projected 3D bounding box in its colour.
        blend_label: the layer whose rendered colours are blended over the image (default: the last one).
        alpha: opacity of the blended render.
        device: torch device to render on.

    Returns:
        ``(H, W, 3)`` uint8 RGB picture.
    """
    from ..render import render_mesh

    h, w = image.shape[:2]
    out = image.copy()
    blend = next((l for l in layers if l.label == blend_label), layers[-1] if layers else None)
    renders = {}
    for layer in layers:
        with torch.no_grad():
            r = render_mesh(mesh, layer.pose.R, layer.pose.t, K, w, h, device=device)
        renders[id(layer)] = r
    if blend is not None:
        r = renders[id(blend)]
        m = r.hard_mask[0].cpu().numpy()
        rgb = (r.rgb[0].permute(1, 2, 0).cpu().numpy() * 255).clip(0, 255).astype(np.float32)
        if mesh.vertex_colors is None and mesh.texture is None:
            rgb[:] = blend.rgb  # geometry-only models: a flat tint
        out[m] = ((1 - alpha) * out[m].astype(np.float32) + alpha * rgb[m]).astype(np.uint8)
    corners = mesh.bbox_corners.astype(np.float64)
    for layer in layers:
        m = renders[id(layer)].hard_mask[0].cpu().numpy().astype(np.uint8)
        contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, contours, -1, layer.rgb, 1, lineType=cv2.LINE_AA)
        uv, z = _project(corners, layer.pose, K)
        uv = uv - 0.5  # to cv2's integer pixel centres
        for a, b in box_edges:
            seg = clip_segment(uv[a], uv[b], w, h) if min(z[a], z[b]) > 1e-6 and np.isfinite(uv[[a, b]]).all() else None
            if seg is None:
                continue  # off the image, or an edge reaching behind the camera
            p, q = (tuple(int(v) for v in np.round(e * 16)) for e in seg)
            cv2.line(out, p, q, layer.rgb, thickness, lineType=cv2.LINE_AA, shift=4)
    y = 18
    for layer in layers:
        cv2.putText(out, layer.label, (8, y), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(out, layer.label, (8, y), cv2.FONT_HERSHEY_SIMPLEX, 0.55, layer.rgb, 1, cv2.LINE_AA)
        y += 20
    return out


def save_png(path: str | Path, image_rgb: np.ndarray) -> Path:
    """Write an RGB (or single-channel) uint8 image as PNG, atomically."""
    def write(p: Path) -> None:
        img = image_rgb if image_rgb.ndim == 2 else cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR)
        if not cv2.imwrite(str(p), img):
            raise OSError(f"cannot write {path}")

    return atomic_write(path, write)
