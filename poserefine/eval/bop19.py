"""The BOP Challenge 2019 pose errors, VSD, MSSD and MSPD, and their thresholds, as bop_toolkit defines them.

Written after bop_toolkit's ``pose_error.py`` (``vsd``, ``mssd``, ``mspd``), ``visibility.py`` (``visib_mode="bop19"``),
``misc.py`` (``depth_im_to_dist_im_fast``, ``project_pts``, ``overlapping_sphere_projections``) and
``scripts/eval_calc_errors.py`` / ``eval_bop19_pose.py`` (the parameters and the shortcuts). Poses are model-to-camera
(``X_cam = R X + t``, metres), the camera OpenCV's (x right, y down, z forward); lengths are metres inside (the
toolkit's are mm: the ratios and pixel errors are the same).

* **VSD** (Visible Surface Discrepancy): the model is rendered at both poses (z-buffer, no culling, the ray through
  each pixel centre ``(u + 0.5, v + 0.5)`` as BOP's renderers), both depths and the test depth become distance
  images (``dist = depth * ||((u - cx) / fx, (v - cy) / fy, 1)||``, the toolkit's pixel ``u``), the visible masks
  follow the bop19 rule (visible where the model is rendered and not behind the test surface by more than
  ``delta``, or the test depth is missing; the estimate's mask also takes the ground truth's visible pixels it
  covers), and for each tolerance ``tau`` the error is ``(#inter pixels with |d_gt - d_est| / diameter >= tau +
  #(union - inter)) / #union`` (1 when the union is empty, or the bounding-sphere projections do not overlap).
  ``delta`` = 15 mm (5 mm for ITODD), ``tau`` in 0.05..0.50 (x diameter).
* **MSSD**: the maximum distance between the model vertices at the estimate and at the ground truth composed with a
  symmetry transformation, minimised over the symmetry transformations (:mod:`poserefine.geometry.symmetry`); infinite
  when the centres are a diameter or more apart (the toolkit's shortcut).
* **MSPD**: the same with the projected vertices, in pixels.

An estimate is correct at a threshold when its error is **strictly** below it: VSD below each of 0.05..0.50 (for
each tau), MSSD below 0.05..0.50 x diameter, MSPD below 5..50 px after scaling by ``640 / image width``.
:meth:`PoseErrors.average_recalls` gives one estimate's share of correct thresholds per error; the dataset score
(matching, targets) is :mod:`poserefine.eval.average_recall`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..geometry.camera import crop_camera
from ..geometry.symmetry import symmetry_transformations
from ..io.mesh import Mesh
from ..render.barycentric import fragments
from ..render.mesh_data import RenderMesh, cached_render_mesh
from ..render.raster import DEFAULT_NEAR, rasterize
from ..render.renderer import camera_vertices

__all__ = [
    "VSD_TAUS", "VSD_THRESHOLDS", "MSSD_THRESHOLDS", "MSPD_THRESHOLDS", "VSD_DELTA", "MSPD_REFERENCE_WIDTH",
    "vsd_delta", "ObjectModel", "PoseErrors", "pose_errors", "mssd", "mspd", "vsd", "vsd_from_depths",
    "distance_image", "visible_mask", "render_depths", "sphere_projections_overlap",
]

# eval_bop19_pose.py's np.arange values, kept as the toolkit has them (0.15000000000000002 ...)
VSD_TAUS = np.arange(0.05, 0.51, 0.05)  # misalignment tolerance, x diameter
VSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)  # VSD is a fraction of pixels
MSSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)  # x diameter
MSPD_THRESHOLDS = np.arange(5, 51, 5)  # pixels at a 640 px wide image
MSPD_REFERENCE_WIDTH = 640.0
VSD_DELTA = 0.015  # metres; visibility tolerance
_VSD_DELTAS = {"itodd": 0.005}  # the toolkit's vsd_deltas that differ from 15 mm


def vsd_delta(dataset_root: str | Path | None) -> float:
    """VSD's visibility tolerance for a dataset, in metres: 5 mm for ITODD, 15 mm for the others (bop_toolkit's
    ``vsd_deltas``), the dataset name being the first ``-``/``_`` token of the root folder's name."""
    if dataset_root is None:
        return VSD_DELTA
    token = Path(dataset_root).resolve().name.replace("_", "-").split("-")[0].lower()
    return _VSD_DELTAS.get(token, VSD_DELTA)


@dataclass
class ObjectModel:
    """What the three errors need of one object: its render mesh, vertices (metres, model frame, float64), diameter
    (metres) and symmetry transformations ``sym_R (S, 3, 3)``, ``sym_t (S, 3)`` metres, the identity first."""

    rmesh: RenderMesh
    points: np.ndarray
    diameter: float
    sym_R: np.ndarray
    sym_t: np.ndarray

    @classmethod
    def from_mesh(cls, mesh: Mesh, diameter: float, discrete=(), continuous=()) -> "ObjectModel":
        """From a mesh (metres) and the symmetries of its ``ObjectInfo`` (none: asymmetric, as bop_toolkit)."""
        sym_R, sym_t = symmetry_transformations(discrete, continuous)
        return cls(cached_render_mesh(mesh), mesh.vertices.astype(np.float64), float(diameter), sym_R, sym_t)


@dataclass(frozen=True)
class PoseErrors:
    """The BOP19 errors of one estimate against one ground-truth pose: ``vsd`` per tau of :data:`VSD_TAUS` (NaN
    without a depth image), ``mssd`` in metres, ``mspd`` in pixels of an ``image_width`` wide image."""

    vsd: np.ndarray
    mssd: float
    mspd: float
    diameter: float
    image_width: int

    def normalized(self) -> dict[str, np.ndarray]:
        """The errors as compared with the thresholds: VSD ``(taus,)``, MSSD / diameter, MSPD x 640 / width."""
        return {"vsd": np.asarray(self.vsd, np.float64), "mssd": np.array([self.mssd / self.diameter]),
                "mspd": np.array([self.mspd * (MSPD_REFERENCE_WIDTH / self.image_width)])}

    def correct(self) -> dict[str, np.ndarray]:
        """Per error, whether it is strictly below each threshold (VSD: ``(taus, thresholds)`` flattened)."""
        e = self.normalized()
        return {"vsd": (e["vsd"][:, None] < VSD_THRESHOLDS[None, :]).reshape(-1),
                "mssd": e["mssd"] < MSSD_THRESHOLDS, "mspd": e["mspd"] < MSPD_THRESHOLDS}

    def average_recalls(self) -> dict[str, float]:
        """One estimate's ``ar_vsd``, ``ar_mssd``, ``ar_mspd`` (shares of correct thresholds) and ``ar``, their mean
        (of MSSD and MSPD alone without depth): the AR of a dataset of this one target."""
        ok = self.correct()
        out = {f"ar_{k}": float(v.mean()) for k, v in ok.items()}
        if np.isnan(self.vsd).any():
            out["ar_vsd"] = math.nan
        parts = [out[k] for k in ("ar_vsd", "ar_mssd", "ar_mspd") if not math.isnan(out[k])]
        out["ar"] = float(np.mean(parts))
        return out


def _posed(points: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray | None) -> np.ndarray:
    """Points ``(N, 3)`` at poses ``R (..., 3, 3)``, ``t (..., 3)``: camera frame, or projected ``(..., N, 2)``
    (``K (R X + t)`` divided by z, as the toolkit's ``project_pts``)."""
    X = points @ np.swapaxes(R, -1, -2) + t[..., None, :]
    if K is None:
        return X
    P = X @ K.T
    return P[..., :2] / P[..., 2:3]


def _min_max_distance(points: np.ndarray, est: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray | None,
                      subset: int = 64) -> float:
    """``min_s max_i ||f(R_s x_i + t_s) - est_i||`` exactly, over ``S`` poses ``(R_s, t_s)``.

    The maximum over a subset of the points is a lower bound of the maximum over all of them, so a pose whose bound
    is already no better than the best full maximum found cannot win: with hundreds of symmetries only a few are
    evaluated on every point.
    """
    if len(R) == 1:
        return float(np.linalg.norm(_posed(points, R[0], t[0], K) - est, axis=-1).max())
    step = max(1, len(points) // subset)
    bound = np.linalg.norm(_posed(points[::step], R, t, K) - est[None, ::step], axis=-1).max(-1)
    best = math.inf
    for s in np.argsort(bound, kind="stable"):
        if bound[s] >= best:
            break
        best = min(best, float(np.linalg.norm(_posed(points, R[s], t[s], K) - est, axis=-1).max()))
    return best


def _symmetric_gt(R_g: np.ndarray, t_g: np.ndarray, sym_R: np.ndarray, sym_t: np.ndarray):
    """The ground truth composed with each symmetry: ``R_g R_s``, ``R_g t_s + t_g``."""
    R_g, t_g = np.asarray(R_g, np.float64), np.asarray(t_g, np.float64).reshape(3)
    return R_g @ sym_R, sym_t @ R_g.T + t_g


def mssd(R_e, t_e, R_g, t_g, points: np.ndarray, sym_R: np.ndarray, sym_t: np.ndarray) -> float:
    """Maximum Symmetry-aware Surface Distance in metres (the toolkit's ``pose_error.mssd``) of the estimate
    ``(R_e, t_e)`` against ``(R_g, t_g)`` (model-to-camera, metres; OpenCV camera), ``points (N, 3)`` model vertices."""
    est = _posed(points, np.asarray(R_e, np.float64), np.asarray(t_e, np.float64).reshape(3), None)
    return _min_max_distance(points, est, *_symmetric_gt(R_g, t_g, sym_R, sym_t), None)


def mspd(R_e, t_e, R_g, t_g, K: np.ndarray, points: np.ndarray, sym_R: np.ndarray, sym_t: np.ndarray) -> float:
    """Maximum Symmetry-aware Projection Distance in pixels (the toolkit's ``pose_error.mspd``) of the estimate
    ``(R_e, t_e)`` against ``(R_g, t_g)`` (model-to-camera, metres; OpenCV camera with intrinsics ``K``)."""
    K = np.asarray(K, np.float64)
    est = _posed(points, np.asarray(R_e, np.float64), np.asarray(t_e, np.float64).reshape(3), K)
    return _min_max_distance(points, est, *_symmetric_gt(R_g, t_g, sym_R, sym_t), K)


def sphere_projections_overlap(radius: float, t1: np.ndarray, t2: np.ndarray) -> bool:
    """Whether the projections of two spheres of ``radius`` centred at ``t1``, ``t2`` (camera frame) overlap,
    approximately (the toolkit's ``misc.overlapping_sphere_projections``; False when a centre has z = 0)."""
    p1, p2 = np.asarray(t1, np.float64).reshape(3), np.asarray(t2, np.float64).reshape(3)
    if p1[2] == 0 or p2[2] == 0:
        return False
    dist = np.linalg.norm(p1[:2] / p1[2] - p2[:2] / p2[2])
    return bool(dist < radius * (1.0 / p1[2] + 1.0 / p2[2]))


def distance_image(depth: np.ndarray, K: np.ndarray, x0: int = 0, y0: int = 0) -> np.ndarray:
    """Depth (z, 0 = none) to the distance from the camera centre, float64, for the window whose top-left pixel is
    ``(x0, y0)`` of the image of ``K``; the ray of pixel ``u`` is ``(u - cx) / fx`` (the toolkit's
    ``depth_im_to_dist_im_fast``, which uses the pixel index, not its centre)."""
    h, w = depth.shape
    xs = (np.arange(x0, x0 + w) - K[0, 2]) / np.float64(K[0, 0])
    ys = (np.arange(y0, y0 + h) - K[1, 2]) / np.float64(K[1, 1])
    d = depth.astype(np.float64)
    return np.sqrt((xs[None, :] * d) ** 2 + (ys[:, None] * d) ** 2 + d ** 2)


def visible_mask(dist_test: np.ndarray, dist_model: np.ndarray, delta: float = VSD_DELTA) -> np.ndarray:
    """bop19 visibility: the model is rendered, and not behind the test surface by more than ``delta`` or the test
    depth is missing (compared in float32, as the toolkit).

    Args:
        dist_test, dist_model: :func:`distance_image` of the sensor depth and of the model's render (metres, 0 =
            none) of one window.
        delta: metres (:func:`vsd_delta`).
    """
    diff = dist_model.astype(np.float32) - dist_test.astype(np.float32)
    return np.logical_and(np.logical_or(diff <= np.float32(delta), dist_test == 0), dist_model > 0)


def vsd_from_depths(depth_test: np.ndarray, depth_est: np.ndarray, depth_gt: np.ndarray, K: np.ndarray,
                    diameter: float, delta: float = VSD_DELTA, taus: np.ndarray = VSD_TAUS,
                    x0: int = 0, y0: int = 0) -> np.ndarray:
    """VSD per tau from the test depth and the two renders of one window (metres, 0 = none; ``(x0, y0)`` its
    top-left pixel in the image of ``K``)."""
    dist_test = distance_image(depth_test, K, x0, y0)
    dist_gt, dist_est = distance_image(depth_gt, K, x0, y0), distance_image(depth_est, K, x0, y0)
    visib_gt = visible_mask(dist_test, dist_gt, delta)
    visib_est = visible_mask(dist_test, dist_est, delta) | (visib_gt & (dist_est > 0))
    inter = visib_gt & visib_est
    union_count = int((visib_gt | visib_est).sum())
    if union_count == 0:
        return np.ones(len(taus))
    dists = np.abs(dist_gt[inter] - dist_est[inter]) / diameter
    costs = (dists[None, :] >= np.asarray(taus)[:, None]).sum(1)
    return (costs + (union_count - int(inter.sum()))) / float(union_count)


def _covering_window(xy: np.ndarray, z: np.ndarray, width: int, height: int, near: float = DEFAULT_NEAR
                  ) -> tuple[int, int, int, int]:
    """``(x0, y0, w, h)``: the pixels whose centres can fall inside the projected vertices ``xy (..., 2)`` (every
    rendered pixel), clipped to the image; the whole image when a vertex is not in front of the camera."""
    if not (z > near).all():
        return 0, 0, width, height
    lo, hi = xy.reshape(-1, 2).min(0), xy.reshape(-1, 2).max(0)
    x0, y0 = max(0, int(math.floor(lo[0])) - 1), max(0, int(math.floor(lo[1])) - 1)
    x1, y1 = min(width, int(math.ceil(hi[0])) + 1), min(height, int(math.ceil(hi[1])) + 1)
    return x0, y0, max(0, x1 - x0), max(0, y1 - y0)


def render_depths(rmesh: RenderMesh, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int, height: int,
                  backend: str = "auto") -> tuple[np.ndarray, tuple[int, int, int, int]]:
    """Depth (z, metres, 0 = background) of the mesh at model-to-camera poses ``R (B, 3, 3)``, ``t (B, 3)`` (metres;
    OpenCV camera) in the window of the
    ``width x height`` image of ``K`` that covers every pose, and that window.

    A z-buffer of the nearest face at each pixel centre, back faces included as in BOP's renderers
    (``cull_face=False``); ``backend`` as :func:`~poserefine.render.raster.rasterize` (``"open3d"``: ray casting).
    """
    with torch.no_grad():
        Rt = torch.as_tensor(np.asarray(R), dtype=torch.float32)
        tt = torch.as_tensor(np.asarray(t), dtype=torch.float32)
        Kt = torch.as_tensor(np.asarray(K), dtype=torch.float32).expand(len(Rt), 3, 3).contiguous()
        cam, z, xy = camera_vertices(Rt, tt, Kt, rmesh.vertices)
        x0, y0, w, h = _covering_window(xy.numpy(), z.numpy(), width, height)
        if w == 0 or h == 0:
            return np.zeros((len(Rt), h, w), np.float32), (x0, y0, w, h)
        Kw = crop_camera(Kt, (x0, y0, w, h), (w, h))  # at whole pixels and scale 1: a shift of the principal point
        xy = xy - torch.tensor([x0, y0], dtype=xy.dtype)
        face = rasterize(rmesh.vertices, rmesh.faces, Rt, tt, Kw, w, h, backend=backend, cull_backfaces=False,
                         raycaster=rmesh.raycaster() if backend == "open3d" else None, projected=(cam, z, xy))
        frags = fragments(xy, z, rmesh.faces, face)
        depth = frags.to_image(frags.depth[:, None]).squeeze(1)
    return depth.numpy(), (x0, y0, w, h)


def vsd(R_e, t_e, R_g, t_g, depth_test: np.ndarray, K: np.ndarray, model: ObjectModel,
        delta: float = VSD_DELTA, taus: np.ndarray = VSD_TAUS) -> np.ndarray:
    """VSD per tau of an estimate against the ground truth (model-to-camera, metres; OpenCV camera with intrinsics
    ``K``) in an image with depth ``depth_test`` (metres, 0 = none)
    (the toolkit's ``pose_error.vsd`` with ``cost_type="step"``, normalised by the diameter, and its shortcut: all
    ones when the bounding-sphere projections do not overlap)."""
    if not sphere_projections_overlap(0.5 * model.diameter, t_e, t_g):
        return np.ones(len(taus))
    height, width = depth_test.shape
    R = np.stack([np.asarray(R_e, np.float64), np.asarray(R_g, np.float64)])
    t = np.stack([np.asarray(t_e, np.float64).reshape(3), np.asarray(t_g, np.float64).reshape(3)])
    depths, (x0, y0, w, h) = render_depths(model.rmesh, R, t, K, width, height)
    if w == 0 or h == 0:
        return np.ones(len(taus))
    test = depth_test[y0:y0 + h, x0:x0 + w]
    return vsd_from_depths(test, depths[0], depths[1], K, model.diameter, delta, taus, x0, y0)


def pose_errors(model: ObjectModel, R_e, t_e, R_g, t_g, K: np.ndarray, width: int,
                depth: np.ndarray | None = None, delta: float = VSD_DELTA) -> PoseErrors:
    """VSD (NaN without ``depth``, metres), MSSD and MSPD of an estimate ``(R_e, t_e)`` against a ground-truth pose
    ``(R_g, t_g)`` (model-to-camera, metres; OpenCV camera) in a ``width`` px wide image with intrinsics ``K`` (MSSD
    infinite when the centres are a diameter or more apart, as the toolkit)."""
    K = np.asarray(K, np.float64)
    if depth is None:
        v = np.full(len(VSD_TAUS), math.nan)
    else:
        v = vsd(R_e, t_e, R_g, t_g, depth, K, model, delta)
    far = np.linalg.norm(np.asarray(t_e, np.float64).reshape(3) - np.asarray(t_g, np.float64).reshape(3)) \
        >= model.diameter
    s = math.inf if far else mssd(R_e, t_e, R_g, t_g, model.points, model.sym_R, model.sym_t)
    p = mspd(R_e, t_e, R_g, t_g, K, model.points, model.sym_R, model.sym_t)
    return PoseErrors(v, s, p, model.diameter, int(width))
