"""Inference with the stage-1 network: detections with poses and visible masks, and BOP-format prediction files.

Poses are model-to-camera (``X_cam = R X + t``), ``t`` in metres, OpenCV camera (x right, y down, z forward).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np
import torch

from ..io.bop_files import write_mask_pred_info
from ..io.frame import Frame
from ..geometry.pose import Pose
from ..settings import setting
from .checkpoint import load_model
from .network import Self6DNet
from .roi import paste_masks

__all__ = ["Detection", "DetectionSettings", "load_model", "predict_frame", "predict_images", "predict_dataset",
           "write_mask_predictions"]


@dataclass(frozen=True)
class DetectionSettings:
    """Which of the network's detections a prediction keeps (the defaults of :func:`predict_images`,
    :func:`predict_frame` and :func:`predict_dataset`)."""

    score_threshold: float = setting(0.05, help="Minimum detection score.")
    max_per_object: int = setting(1, min=1, help="Detections kept per object and image.")


@dataclass
class Detection:
    """One detected object: BOP ``obj_id``, ``score`` in [0, 1], ``box`` xyxy pixels, ``pose`` (model-to-camera,
    metres) and visible ``mask`` ``(H, W)`` bool of the full image."""

    obj_id: int
    score: float
    box: np.ndarray
    pose: Pose
    mask: np.ndarray


@torch.no_grad()
def predict_images(network: Self6DNet, images: torch.Tensor, K: torch.Tensor, obj_ids: Sequence[int] | None = None,
                   score_threshold: float = DetectionSettings.score_threshold,
                   max_per_object: int = DetectionSettings.max_per_object, mask_threshold: float = 0.5,
                   full_size: tuple[int, int] | None = None) -> list[list[Detection]]:
    """Detections per image of a batch ``images`` ``(B, 3, H, W)`` RGB in [0, 1] with intrinsics ``K`` ``(B, 3, 3)``.

    Keeps, per image and object, the ``max_per_object`` best-scoring detections above ``score_threshold``, sorted by
    decreasing score; ``obj_ids`` restricts the objects (None: all the network knows). ``full_size`` ``(W, H)``: the
    images are resized copies (``K`` scaled to match) of frames of that size; boxes and masks are returned in it.
    """
    was_training = network.training
    network.eval()
    try:
        dev = next(network.parameters()).device
        images, K = images.to(dev, torch.float32), K.to(dev, torch.float32)
        # the ROI branches run on every kept detection: keep a few per object, not FCOS's usual 100
        keep = max(10, 3 * max_per_object * len(network.config.obj_ids))
        out = network(images, K, score_threshold=score_threshold, max_detections=keep)
    finally:
        network.train(was_training)
    B, _, H, W = images.shape
    scale = torch.ones(4, device=dev)
    if full_size is not None:
        scale = torch.tensor([full_size[0] / W, full_size[1] / H] * 2, device=dev)
        W, H = full_size
    rois, boxes = out["rois"] * scale, out["boxes"] * scale
    probs = paste_masks(torch.sigmoid(out["mask_logits"]), rois, H, W) if len(rois) else None
    table = network.config.obj_ids
    wanted = set(table if obj_ids is None else obj_ids)
    res: list[list[Detection]] = [[] for _ in range(B)]
    counts: dict[tuple[int, int], int] = {}
    for i in torch.argsort(out["scores"], descending=True).tolist():
        b, obj = int(out["batch_idx"][i]), table[int(out["labels"][i])]
        if obj not in wanted or counts.get((b, obj), 0) >= max_per_object:
            continue
        counts[(b, obj)] = counts.get((b, obj), 0) + 1
        pose = Pose(out["R"][i].double().cpu().numpy(), out["t"][i].double().cpu().numpy())
        res[b].append(Detection(obj, float(out["scores"][i]), boxes[i].cpu().numpy(), pose,
                                (probs[i] > mask_threshold).cpu().numpy()))
    return res


def predict_frame(network: Self6DNet, frame: Frame, obj_ids: Sequence[int] | None = None,
                  score_threshold: float = DetectionSettings.score_threshold,
                  max_per_object: int = DetectionSettings.max_per_object) -> list[Detection]:
    """Detections (poses model-to-camera in metres, OpenCV camera; full-image masks) in one :class:`Frame`.

    The frame is resized to the network's training ``input_size`` when it has one (K scaled to match).
    """
    rgb, K = frame.rgb, frame.K.copy()
    size = network.config.input_size
    if size is not None and tuple(size) != (frame.width, frame.height):
        rgb = cv2.resize(rgb, tuple(int(v) for v in size), interpolation=cv2.INTER_AREA)
        # pixel-corner convention: x' = x * sx for every image-plane coordinate, principal point included
        K[0] *= size[0] / frame.width
        K[1] *= size[1] / frame.height
    img = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float()[None] / 255.0
    return predict_images(network, img, torch.from_numpy(K).float()[None], obj_ids, score_threshold, max_per_object,
                          full_size=(frame.width, frame.height))[0]


def write_mask_predictions(scene_dir: Path, masks: dict[int, list[tuple[Detection, int]]]) -> Path:
    """Write ``scene_dir/mask_pred_info.json`` and ``scene_dir/mask_pred/<im>_<idx>.png`` (255 = object) for
    ``masks`` = {im_id: [(detection, pred_idx), ...]}; the info file lists paths relative to ``scene_dir``."""
    entries = {im_id: [(det.obj_id, idx, det.score, det.mask) for det, idx in dets] for im_id, dets in masks.items()}
    return write_mask_pred_info(scene_dir, entries)


def predict_dataset(model: Self6DNet | str | Path, root, out_dir: str | Path, split: str = "test",
                    scene_ids: Sequence[int] | None = None, obj_ids: Sequence[int] | None = None, device: str = "cpu",
                    score_threshold: float = DetectionSettings.score_threshold,
                    max_per_object: int = DetectionSettings.max_per_object,
                    on_image: Callable[[int, int], None] | None = None) -> dict:
    """Run the network on every image of a BOP split (``root`` a BOP root, or an opened dataset such as a
    :class:`poserefine.io.folder.FolderDataset`) and write ``out_dir/results.csv`` (BOP results: poses, scores,
    per-image seconds) and ``out_dir/mask_pred/<scene:06d>/mask_pred_info.json`` with the predicted visible masks.

    Returns a summary dict (images, detections, seconds per image).
    """
    from ..io.bop import BopDataset
    from ..io.bop_files import PoseEstimate, scene_folder_name, write_results_csv

    net = load_model(model, device) if isinstance(model, (str, Path)) else model
    ds = root if isinstance(root, BopDataset) else BopDataset(root, split=split)
    out_dir = Path(out_dir)
    estimates: list[PoseEstimate] = []
    per_scene: dict[int, dict[int, list]] = {}
    n_images, total_time = 0, 0.0
    for ref in ds.frames(scene_ids):
        frame = ds.load_frame(ref.scene_id, ref.im_id, with_depth=False)
        start = time.perf_counter()
        dets = predict_frame(net, frame, obj_ids, score_threshold, max_per_object)
        elapsed = time.perf_counter() - start
        n_images, total_time = n_images + 1, total_time + elapsed
        estimates += [PoseEstimate(ref.scene_id, ref.im_id, d.obj_id, d.pose, d.score, elapsed) for d in dets]
        per_scene.setdefault(ref.scene_id, {})[ref.im_id] = [(d, i) for i, d in enumerate(dets)]
        if on_image is not None:
            on_image(ref.scene_id, ref.im_id)
    write_results_csv(out_dir / "results.csv", estimates)
    for scene_id, masks in per_scene.items():
        write_mask_predictions(out_dir / "mask_pred" / scene_folder_name(scene_id), masks)
    return {"images": n_images, "detections": len(estimates), "seconds_per_image": total_time / max(n_images, 1)}
