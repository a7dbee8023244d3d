"""Second-order steps for the full-size stage: Levenberg-Marquardt on (R, t), with L_geom's Gauss-Newton matrix as
the curvature and the whole L_self's gradient as the direction (issue 29: how ICP converges in about ten steps).

Near the optimum, where the coarse stage leaves a start, L_geom dominates the loss and is a sum of point distances
whose curvature is known in closed form; Adam's normalised steps, of the same size whatever the curvature, circle
the optimum there until the schedule has shrunk them. The step here solves

    (H + lambda (diag(H) + mu I)) delta = -g

with ``g`` the gradient of the whole loss (every term, so the minimum is L_self's, not L_geom's) and ``H`` the
iteratively reweighted point-to-plane Gauss-Newton matrix of ``eta L_geom`` (:func:`geom_gauss_newton`): per
rendered point seen in M^P, ``J = [(X - t) x n, n]`` (a turn ``delta_w`` about the camera origin and a shift
``delta_t`` move the surface at ``X``, normal ``n``, by ``n . (delta_w x (X - t) + delta_t)``), weighted by one over
its distance to the observed surface (the chamfer distance is a mean of distances, not of squares: this majorises
it). A step whose loss is higher is taken back and tried again with more damping (:class:`LevenbergMarquardt`);
the terms without a curvature here (the mask, the appearance terms) act through ``g`` and the damping. Where no
damping lowers the loss though the model promises a clear decrease (a kink: the nearest neighbours, the silhouette's
edge or the occlusion test switching) while the loss was still falling, the start is stuck and goes back to the
optimizer's steps. Poses are
model-to-camera, metres, OpenCV camera; rotation steps are rotation vectors (radians) in the camera frame, applied on
the left (``R' = exp([delta_w]_x) R``).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Literal, Sequence

import torch
from torch import Tensor

from ..geometry import backproject_depth, rotvec_to_matrix
from ..losses.geometric import SensorCloud, nearest_neighbors, sample_pixels
from ..render.renderer import RenderOutput

__all__ = ["geom_gauss_newton", "LevenbergMarquardt", "LMOutcome", "LMStatus"]


@torch.no_grad()
def geom_gauss_newton(out: RenderOutput, target_mask: Tensor, sensor_depth: Tensor, clouds: list[SensorCloud],
                      R: Tensor, t: Tensor, normals: Tensor, weight: float, rows: Sequence[int] | None = None,
                      max_points: int = 500, floor: float = 5e-4) -> Tensor:
    """``(N, 6, 6)`` float64 Gauss-Newton matrix of ``weight * L_geom`` in ``(delta_w, delta_t)`` (module doc), for
    the ``N`` images ``rows`` of a batch of ``B`` (default: all).

    Args:
        out: the render of the ``B`` poses in their windows (its depth, hard mask, face index and K are read).
        target_mask: ``(B, S, S)`` M^P; sensor_depth: ``(B, S, S)`` metres (0: none).
        clouds: per image, L_geom's observed cloud (:class:`~poserefine.losses.SensorCloud`: its points, its KD-tree
            on the CPU, and the window's pixel keys, which pick the same pixels as L_geom's sample).
        R: ``(B, 3, 3)``, t: ``(B, 3)`` the rendered poses.
        normals: ``(F, 3)`` model-frame face normals of the rendered mesh, of any length
            (:meth:`~poserefine.render.RenderMesh.face_planes`'s; the sign does not matter).
        weight: L_geom's weight in the loss.
        rows: the images to compute, in the order returned.
        max_points: rendered points per image (the matrix needs far fewer than the loss).
        floor: metres; distances below it count as it (the reweighting's 1 / d would grow without bound).

    Images with no rendered point seen in M^P get a zero matrix.
    """
    rows = range(out.depth.shape[0]) if rows is None else rows
    H = torch.zeros(len(rows), 6, 6, dtype=torch.float64, device=out.depth.device)
    for i, b in enumerate(rows):
        seen = out.hard_mask[b] & (out.depth[b] > 0) & (target_mask[b] > 0.5) & (sensor_depth[b] > 0)
        cloud = clouds[b]
        if len(cloud.points) == 0 or not bool(seen.any()):
            continue
        seen = sample_pixels(seen, max_points, keys=cloud.keys)
        X = backproject_depth(out.depth[b].detach(), out.K[b], seen)
        nearest = cloud.points[nearest_neighbors(X, cloud.points, tree=cloud.tree).to(X.device)]
        X = X.double()
        n = normals[out.face_index[b][seen]]
        n = (n / n.norm(dim=1, keepdim=True).clamp(min=1e-20)).double() @ R[b].detach().double().T
        w = 1.0 / (X - nearest.double()).norm(dim=1).clamp(min=floor)
        J = torch.cat([torch.linalg.cross(X - t[b].detach().double(), n, dim=1), n], dim=1)
        # both directions of the chamfer distance see the same surfaces: twice one direction's curvature
        H[i] = 2.0 * weight * (J.T * w) @ J / len(X)
    return H


LMStatus = Literal["stepping", "converged", "stuck"]
"""A row after a step: it goes on; it has converged (no step lowers its loss, and the undamped step would lower it by
little: it sits at a minimum); it is stuck (no step lowers its loss, though the quadratic model says one far off
would: a kink of the loss, where the optimizer's fixed-size steps should take over)."""


@dataclass
class LMOutcome:
    """One row's step: the pose to evaluate next (the accepted one once the row has stopped), whether the last
    evaluated pose was accepted, and the row's :data:`LMStatus`."""

    R: Tensor
    t: Tensor
    accepted: bool
    status: LMStatus


@dataclass
class _Accepted:
    R: Tensor
    t: Tensor
    loss: float
    grad: Tensor
    H: Tensor


class LevenbergMarquardt:
    """Per-row Levenberg-Marquardt on poses: accept a pose whose loss is not higher than the last accepted one (and
    shrink the damping), else go back to that one (and grow it); step from the accepted pose (module doc).

    Args:
        damping: the first ``lambda`` and its floor; up, down: its factors after a rejected and an accepted pose.
        max_damping: a row whose damping grows past this has stopped: converged, or stuck (:data:`LMStatus`).
        mu: the damping's floor for directions ``H`` does not constrain (the mask alone decides them).
        max_rot, max_trans: a step is scaled down to at most this turn (radians) and shift (metres).
        tol_rot, tol_trans: an accepted pose whose next step is below both has converged.
        min_decrease: a row that stops whose undamped step promises to lower the loss by less than this fraction of
            it has converged; else it is stuck, unless:
        window, min_progress: a row that stops whose accepted loss fell by less than ``min_progress`` of it over its
            last ``window`` evaluations has converged too (it had levelled off, as the schedule's plateau test asks).
    """

    def __init__(self, damping: float = 1e-2, up: float = 10.0, down: float = 3.0, max_damping: float = 1e2,
                 mu: float = 1.0, max_rot: float = 0.01, max_trans: float = 0.002, tol_rot: float = 1e-4,
                 tol_trans: float = 1e-5, min_decrease: float = 2e-3, window: int = 8, min_progress: float = 0.01):
        self.damping0, self.up, self.down, self.max_damping, self.mu = damping, up, down, max_damping, mu
        self.max_rot, self.max_trans, self.tol_rot, self.tol_trans = max_rot, max_trans, tol_rot, tol_trans
        self.min_decrease, self.window, self.min_progress = min_decrease, window, min_progress
        self._accepted: dict[int, _Accepted] = {}
        self._damping: dict[int, float] = {}
        self._history: dict[int, deque[float]] = {}  # per row, the accepted loss after its last evaluations

    def _delta(self, acc: _Accepted, lam: float) -> Tensor:
        eye = torch.eye(6, dtype=torch.float64, device=acc.H.device)
        return torch.linalg.solve(acc.H + lam * (torch.diag(torch.diagonal(acc.H)) + self.mu * eye), -acc.grad)

    def step(self, row: int, R: Tensor, t: Tensor, loss: float, grad: Tensor, H: Tensor) -> LMOutcome:
        """The next pose of ``row`` from its evaluated pose ``R`` ``(3, 3)``, ``t`` ``(3,)``, its loss, the loss's
        gradient ``(6,)`` in ``(delta_w, delta_t)`` and ``H`` ``(6, 6)`` there."""
        acc = self._accepted.get(row)
        accepted = acc is None or (math.isfinite(loss) and loss <= acc.loss)
        if accepted:
            lam = self.damping0 if acc is None else max(self.damping0, self._damping[row] / self.down)
            acc = self._accepted[row] = _Accepted(R.double(), t.double(), loss, grad.double(), H.double())
        history = self._history.setdefault(row, deque(maxlen=self.window + 1))
        history.append(acc.loss)
        if not accepted:
            lam = self._damping[row] * self.up
            if lam > self.max_damping:
                # the quadratic model's own decrease for the undamped step: small at a minimum, large at a kink;
                # a loss that had levelled off is at a minimum whatever the model (terms it has no curvature of)
                promised = -0.5 * float(acc.grad @ self._delta(acc, self.damping0))
                before = history[0]  # the accepted loss `window` evaluations ago (or the first)
                levelled = before - acc.loss < self.min_progress * abs(before)
                stopped = "converged" if promised < self.min_decrease * abs(acc.loss) or levelled else "stuck"
                return LMOutcome(acc.R, acc.t, False, stopped)
        self._damping[row] = lam
        delta = self._delta(acc, lam)
        dw, dt = delta[:3], delta[3:]
        scale = min(1.0, self.max_rot / max(float(dw.norm()), 1e-30), self.max_trans / max(float(dt.norm()), 1e-30))
        dw, dt = dw * scale, dt * scale
        if accepted and float(dw.norm()) < self.tol_rot and float(dt.norm()) < self.tol_trans:
            return LMOutcome(acc.R, acc.t, True, "converged")
        return LMOutcome(rotvec_to_matrix(dw) @ acc.R, acc.t + dt, accepted, "stepping")
