"""What one refinement call sets up once, before its loop: the starts checked and rendered in the full frame, each
start's target mask M^P and notes, the L_self for the mesh (:class:`RefineLosses`), and the comparison stages.

Poses are model-to-camera, metres, OpenCV camera (x right, y down, z forward).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ..errors import InputError
from ..geometry.pose import Pose
from ..io.frame import Frame
from ..io.mesh import Mesh
from ..losses import APPEARANCE_TERMS, LossWeights, PerceptualLoss, SelfLoss
from ..losses.objective import make_self_loss
from ..render import RenderMesh, RenderOutput, render
from ..render.mesh_data import cached_render_mesh
from ..render.silhouette import DIBR_SIGMA_PX2
from .config import RefineConfig
from .masks import fallback_mask
from .stages import COARSE, FINE, Stage
from .start_state import StartState
from .window import ComparisonWindow

__all__ = ["RefineLosses", "PreparedStarts", "pose_tensors", "prepare_starts", "add_starts", "start_states",
           "build_stages", "target_mask"]


class RefineLosses:
    """The L_self a refiner compares with: the settings' own, the same without the appearance terms for a mesh
    without colours, and each one's coarse-window variant; the variants are made on first use and kept.

    Args:
        config: the refiner's settings (objective, weights, L_geom and silhouette settings, device).
        perceptual: a shared :class:`PerceptualLoss` (built here when the weight is non-zero and none is given).
    """

    def __init__(self, config: RefineConfig, perceptual: PerceptualLoss | None = None):
        self.config = config
        if config.weights.perceptual > 0 and perceptual is None:
            perceptual = PerceptualLoss()
        self.full = self._make(config.weights, perceptual)
        self._flat: SelfLoss | None = None
        self._coarse: dict[int, SelfLoss] = {}

    def _make(self, weights: LossWeights, perceptual: PerceptualLoss | None) -> SelfLoss:
        cfg = self.config
        return make_self_loss(cfg.objective_in_effect, weights, perceptual, cfg.geom_max_points, cfg.geom_max_distance,
                              cfg.sigma, cfg.perceptual_size).to(cfg.device)

    def for_mesh(self, mesh: Mesh) -> tuple[SelfLoss, list[str]]:
        """The loss for this mesh, and the notes saying what was switched off for it."""
        flat = mesh.vertex_colors is None and mesh.texture is None
        active = [term for term in APPEARANCE_TERMS if getattr(self.config.weights, term) > 0]
        if not (flat and active and self.config.appearance == "auto"):
            return self.full, []
        if self._flat is None:
            self._flat = self._make(self.config.weights.without(*APPEARANCE_TERMS), self.full.perceptual)
        return self._flat, [f"the mesh has neither vertex colours nor a texture: {', '.join(active)} off "
                            "(its render is flat; appearance='on' compares it all the same)"]

    def coarse(self, loss: SelfLoss) -> SelfLoss:
        """The coarse window's L_self for the full-size ``loss``: the same without L_perceptual unless
        ``config.coarse_perceptual``."""
        if self.config.coarse_perceptual or loss.weights.perceptual <= 0:
            return loss
        if id(loss) not in self._coarse:
            self._coarse[id(loss)] = self._make(loss.weights.without("perceptual"), loss.perceptual)
        return self._coarse[id(loss)]

    def notes(self, loss: SelfLoss, active_terms: tuple[str, ...], window: ComparisonWindow) -> list[str]:
        """What the run cannot do with ``loss`` in ``window``: no perceptual weights, no depth to tell occlusion."""
        notes = []
        if self.config.weights.perceptual > 0 and "perceptual" not in active_terms and loss is self.full:
            notes.append("perceptual term off: no ImageNet AlexNet weights")
        if window.occlusion_tolerance is not None and window.sensor_depth is None:
            notes.append("no depth: occlusion cannot be told (rendered pixels outside M^P count against the pose)")
        return notes


@dataclass
class PreparedStarts:
    """The checked starts and their initial full-frame silhouettes ``(B, H, W)`` and depths ``(B, H, W)``."""

    poses: list[Pose]
    labels: list[str]
    rmesh: RenderMesh
    init_masks: np.ndarray
    init_depths: np.ndarray


def pose_tensors(poses: list[Pose], device: torch.device) -> tuple[Tensor, Tensor]:
    """``(B, 3, 3)`` R and ``(B, 3)`` t, float32."""
    f32 = dict(dtype=torch.float32, device=device)
    return torch.as_tensor(np.stack([p.R for p in poses]), **f32), torch.as_tensor(np.stack([p.t for p in poses]), **f32)


def _check_mask(mask: np.ndarray | None, frame: Frame) -> None:
    if mask is None:
        return
    if mask.shape != (frame.height, frame.width):
        raise InputError("mask", f"mask is {mask.shape[1]}x{mask.shape[0]}, the frame {frame.width}x{frame.height}")
    if not mask.any():
        raise InputError("mask", "mask is empty (no object pixel)")


def _initial_render(rmesh: RenderMesh, poses: list[Pose], frame: Frame, labels: list[str]) -> RenderOutput:
    """Full-frame render at the initial poses (the box and the fallback mask start from it); none may be empty."""
    for pose, label in zip(poses, labels):
        pose.check(label)
    R0, t0 = pose_tensors(poses, rmesh.device)
    K = torch.as_tensor(frame.K, dtype=torch.float32, device=rmesh.device)
    with torch.no_grad():
        full = render(rmesh, R0, t0, K, frame.width, frame.height)
    for label, covered in zip(labels, full.hard_mask.flatten(1).any(1).tolist()):
        if not covered:
            raise InputError(label, "the object is not visible at the initial pose (empty render)")
    return full


def prepare_starts(frame: Frame, mesh: Mesh, poses: list[Pose], labels: list[str], mask: np.ndarray | None,
                   device: torch.device | str) -> PreparedStarts:
    """Check the poses, render them in the full frame (none may be empty) and check the mask."""
    rmesh = cached_render_mesh(mesh, torch.device(device))
    init = _initial_render(rmesh, poses, frame, labels)
    _check_mask(mask, frame)
    return PreparedStarts(poses, labels, rmesh, init.hard_mask.cpu().numpy(), init.depth.cpu().numpy())


def add_starts(prepared: PreparedStarts, poses: list[Pose], labels: list[str], frame: Frame) -> PreparedStarts:
    """``prepared`` and more ``poses`` after it, checked and rendered like them (the first ones are not rendered
    again); ``labels`` names all of them."""
    more = _initial_render(prepared.rmesh, poses, frame, labels[len(prepared.poses):])
    return PreparedStarts(prepared.poses + poses, labels, prepared.rmesh,
                          np.concatenate([prepared.init_masks, more.hard_mask.cpu().numpy()]),
                          np.concatenate([prepared.init_depths, more.depth.cpu().numpy()]))


def target_mask(mask: np.ndarray | None, init_mask: np.ndarray, init_depth: np.ndarray, frame: Frame,
                mesh: Mesh) -> tuple[np.ndarray, str]:
    """M^P and where it came from: the given mask, or the fallback from the initial render and the depth."""
    if mask is not None:
        return mask.astype(bool), "given"
    return fallback_mask(init_mask, init_depth, frame.depth, mesh.diameter, frame.K)


def start_states(frame: Frame, mesh: Mesh, prepared: PreparedStarts, mask: np.ndarray | None, config: RefineConfig,
                 mask_source: str = "given") -> list[StartState]:
    """Per start: the target mask M^P (given, or the fallback from its initial render) and the notes;
    ``mask_source`` names where a given mask came from."""
    states = []
    for k, pose in enumerate(prepared.poses):
        notes: list[str] = []
        target, source = target_mask(mask, prepared.init_masks[k], prepared.init_depths[k], frame, mesh)
        source = mask_source if mask is not None else source
        if source != "given":
            notes.append(f"no mask given: using the {source} estimate of M^P")
        if frame.depth is None and config.weights.geom > 0:
            notes.append("no depth: the geometric term is off (RGB-only refinement)")
        states.append(StartState(prepared.labels[k], pose, target, source, notes,
                                 f"completed {config.iters} iterations", pose))
    return states


def build_stages(frame: Frame, mesh: Mesh, starts: list[StartState], box_masks: np.ndarray | list[np.ndarray],
                 loss: SelfLoss, losses: RefineLosses, config: RefineConfig) -> list[Stage]:
    """The full-size stage (compared with ``loss``) and, with a coarse size and a schedule, the same boxes at the
    coarse size (with ``losses.coarse(loss)``), where every start then begins; the coarse blur is the full-size one
    scaled to the coarse pixels, so the silhouette is the same in the image. The windows' boxes come from
    ``box_masks``; each window takes the render's aggregation and the object's occlusion tolerance from its loss's
    objective."""
    cfg = config
    extent = None if cfg.geom_extent is None else cfg.geom_extent * mesh.diameter  # diameters -> metres

    def stage(name: str, size: int, sigma: float | None, stage_loss: SelfLoss, points: int | None = None) -> Stage:
        return Stage(name, ComparisonWindow.from_frame(
            frame, [s.target_mask for s in starts], box_masks, size, cfg.crop_scale, stage_loss, cfg.seed,
            geom_max_extent=extent, device=cfg.device, silhouette_sigma=sigma, geom_max_points=points,
            diameter=mesh.diameter, aggregate=cfg.aggregate), stage_loss)

    stages = [stage(FINE, cfg.crop_size, cfg.sigma, loss)]
    coarse = cfg.coarse_size_used
    if coarse is not None:
        base = DIBR_SIGMA_PX2 if cfg.sigma is None else cfg.sigma
        stages.append(stage(COARSE, coarse, base * (coarse / cfg.crop_size) ** 2, losses.coarse(loss),
                            cfg.coarse_geom_max_points))
        for s in starts:
            s.stage = COARSE
    return stages
