"""Pictures of poses: rendered colours blended over the image, silhouette contours and projected 3D boxes.

Colours follow the paper's figures: ground truth blue, initial red, refined green. Line widths and the legend scale
with the picture (:func:`line_scale`); the legend sits on a filled dark box, legible on any photo.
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

__all__ = ["PoseLayer", "COLORS", "LEGEND_NAMES", "draw_pose_overlay", "draw_legend", "legend_size", "line_scale",
           "save_png", "box_edges", "clip_segment"]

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


LEGEND_NAMES = {"gt": "ground truth", "init": "initial", "refined": "refined", "pose": "pose"}
"""What the legend says for each layer label (other labels are written as they are)."""


def line_scale(height: int, width: int) -> float:
    """Size of the drawing relative to a 640 x 480 picture: ``min(H, W) / 480`` (2.25 at 1920 x 1080)."""
    return max(min(height, width), 1) / 480.0


def _px(v: float) -> int:
    return max(1, int(v + 0.5))


@dataclass(frozen=True)
class _LegendMetrics:
    """The legend's sizes in pixels at one :func:`line_scale` (font scale, text stroke, padding, gaps, line sample)."""

    font: float
    stroke: int
    pad: int
    gap: int
    margin: int
    swatch: int
    line: int

    @classmethod
    def at(cls, height: int, width: int) -> "_LegendMetrics":
        s = line_scale(height, width)
        return cls(0.6 * s, _px(1.4 * s), _px(7 * s), _px(6 * s), _px(6 * s), _px(22 * s), _px(3 * s))


def legend_size(labels: list[str], height: int, width: int) -> tuple[int, int]:
    """``(width, height)`` in pixels of the legend box for ``labels`` on an ``height x width`` picture."""
    m = _LegendMetrics.at(height, width)
    font, th, pad, gap, swatch = m.font, m.stroke, m.pad, m.gap, m.swatch
    sizes = [cv2.getTextSize(LEGEND_NAMES.get(l, l), cv2.FONT_HERSHEY_SIMPLEX, font, th) for l in labels]
    text_h = max(sz[0][1] + sz[1] for sz in sizes)  # ascent + descent
    w = pad + swatch + gap + max(sz[0][0] for sz in sizes) + pad
    h = pad + len(labels) * text_h + (len(labels) - 1) * gap + pad
    return w, h


def draw_legend(out: np.ndarray, layers: list[PoseLayer], occupied: np.ndarray | None = None,
                box_alpha: float = 0.72) -> tuple[int, int, int, int]:
    """Draw the legend in place: each layer's colour as a line sample and its name in white, on a dark filled box.

    Sizes follow :func:`line_scale`, so the legend is as legible at 1920 x 1080 as at 640 x 480, and the box makes
    it legible on any photo (dark or bright). The box goes in the first corner (top-left, top-right, bottom-left,
    bottom-right) that covers the fewest ``occupied`` pixels (the drawn silhouettes).

    Returns:
        the box ``(x0, y0, x1, y1)``, pixels, ``x1`` and ``y1`` exclusive.
    """
    h, w = out.shape[:2]
    if not layers:
        return 0, 0, 0, 0
    metrics = _LegendMetrics.at(h, w)
    font, th, pad, gap, margin = metrics.font, metrics.stroke, metrics.pad, metrics.gap, metrics.margin
    labels = [l.label for l in layers]
    bw, bh = legend_size(labels, h, w)
    bw, bh = min(bw, w), min(bh, h)
    right, bottom = w - margin - bw, h - margin - bh
    corners = [(margin, margin), (right, margin), (margin, bottom), (right, bottom)]
    corners = [(max(0, x), max(0, y)) for x, y in corners]
    if occupied is not None and occupied.any():
        x0, y0 = min(corners, key=lambda c: int(occupied[c[1]:c[1] + bh, c[0]:c[0] + bw].sum()))
    else:
        x0, y0 = corners[0]
    x1, y1 = x0 + bw, y0 + bh
    region = out[y0:y1, x0:x1].astype(np.float32)
    out[y0:y1, x0:x1] = ((1 - box_alpha) * region + box_alpha * np.array([20, 20, 24], np.float32)).astype(np.uint8)
    text_h = (bh - 2 * pad - (len(labels) - 1) * gap) / len(labels)
    swatch, line_w = metrics.swatch, metrics.line
    for k, layer in enumerate(layers):
        top = y0 + pad + k * (text_h + gap)
        mid = int(round(top + text_h / 2))
        cv2.line(out, (x0 + pad, mid), (x0 + pad + swatch, mid), layer.rgb, line_w, lineType=cv2.LINE_AA)
        name = LEGEND_NAMES.get(layer.label, layer.label)
        (_, asc), desc = cv2.getTextSize(name, cv2.FONT_HERSHEY_SIMPLEX, font, th)
        base = int(round(top + (text_h - asc - desc) / 2 + asc))
        cv2.putText(out, name, (x0 + pad + swatch + gap, base), cv2.FONT_HERSHEY_SIMPLEX, font, (245, 245, 245), th,
                    cv2.LINE_AA)
    return x0, y0, x1, y1


def draw_pose_overlay(
    image: np.ndarray,
    mesh: Mesh,
    K: np.ndarray,
    layers: list[PoseLayer],
    blend_label: str | None = None,
    alpha: float = 0.55,
    thickness: int | None = None,
    device: str = "cpu",
    legend: bool = True,
) -> np.ndarray:
    """Draw poses over an RGB image.

    Each layer gets the outer contour of its rendered silhouette and, thinner and under the contours, its projected
    3D bounding box, in its colour; a legend on a filled box names the colours. Line widths and the legend scale
    with :func:`line_scale` (``min(H, W) / 480``). Costs one full-frame render per layer (no_grad).

    Args:
        image: ``(H, W, 3)`` uint8 RGB.
        mesh: the object model (metres).
        K: ``(3, 3)`` intrinsics of ``image``.
        layers: poses to draw, later ones on top.
        blend_label: the layer whose rendered colours are blended over the image (default: the last one).
        alpha: opacity of the blended render (0: none).
        thickness: width of the box lines in pixels (default ``1.25 * min(H, W) / 480``: 1 px at 640 x 480, 3 px at
            1920 x 1080); the contours are wider (default ``2.25 * min(H, W) / 480``: 2 px, 5 px), one pixel wider
            than a given ``thickness``.
        device: torch device to render on.
        legend: draw the legend.

    Returns:
        ``(H, W, 3)`` uint8 RGB picture.
    """
    from ..render import render_mesh

    h, w = image.shape[:2]
    s = line_scale(h, w)
    box_w = thickness if thickness is not None else _px(1.25 * s)
    contour_w = thickness + 1 if thickness is not None else _px(2.25 * s)
    out = np.array(image, copy=True, order="C")  # cv2 draws into C-contiguous arrays
    blend = next((l for l in layers if l.label == blend_label), layers[-1] if layers else None)
    masks, blend_rgb = [], None
    for layer in layers:
        with torch.no_grad():
            r = render_mesh(mesh, layer.pose.R, layer.pose.t, K, w, h, device=device)
        masks.append(r.hard_mask[0].cpu().numpy())
        if layer is blend:
            blend_rgb = r.rgb[0].permute(1, 2, 0).cpu().numpy()
    if blend is not None and alpha > 0:
        m = masks[next(k for k, l in enumerate(layers) if l is blend)]
        if mesh.vertex_colors is None and mesh.texture is None:
            rgb = np.asarray(blend.rgb, np.float32)  # geometry-only models: a flat tint
        else:
            rgb = (blend_rgb[m] * 255).clip(0, 255).astype(np.float32)
        out[m] = ((1 - alpha) * out[m].astype(np.float32) + alpha * rgb).astype(np.uint8)
    corners = mesh.bbox_corners.astype(np.float64)
    for layer in layers:  # the boxes first: thin, under every contour
        uv, z = _project(corners, layer.pose, K)
        uv = uv - 0.5  # to cv2's integer pixel centres
        for a, b in box_edges:
            seg = clip_segment(uv[a], uv[b], w, h) if min(z[a], z[b]) > 1e-6 and np.isfinite(uv[[a, b]]).all() else None
            if seg is None:
                continue  # off the image, or an edge reaching behind the camera
            p, q = (tuple(int(v) for v in np.round(e * 16)) for e in seg)
            cv2.line(out, p, q, layer.rgb, box_w, lineType=cv2.LINE_AA, shift=4)
    for layer, m in zip(layers, masks):  # the silhouettes' outer contours, later layers on top
        contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, contours, -1, layer.rgb, contour_w, lineType=cv2.LINE_AA)
    if legend and layers:
        occupied = np.logical_or.reduce(masks) if masks else None
        draw_legend(out, layers, occupied)
    return out


def save_png(path: str | Path, image_rgb: np.ndarray) -> Path:
    """Write an RGB (or single-channel) uint8 image as PNG, atomically."""
    def write(p: Path) -> None:
        img = image_rgb if image_rgb.ndim == 2 else cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR)
        if not cv2.imwrite(str(p), img):
            raise OSError(f"cannot write {path}")

    return atomic_write(path, write)
