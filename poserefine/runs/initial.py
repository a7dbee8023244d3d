"""Where initial poses come from when no pose file is given: the pose network (on one frame or a whole dataset), or
the ``init.csv`` a plain folder carries.

Poses are model-to-camera in the OpenCV camera, metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import InputError
from ..geometry.pose import Pose
from ..io.bop import BopDataset
from ..io.folder import FolderDataset
from ..io.frame import Frame

__all__ = ["NetworkInitialPose", "network_initial_pose", "predict_initial_poses", "folder_initial_poses"]


@dataclass
class NetworkInitialPose:
    """The pose network's best detection in a frame: pose (checked), full-image visible mask ``(H, W)`` bool,
    object id and detection score."""

    pose: Pose
    mask: np.ndarray
    obj_id: int
    score: float


def network_initial_pose(checkpoint: str | Path, frame: Frame, obj_id: int | None = None,
                         device: str = "cpu") -> NetworkInitialPose:
    """Run the network of ``checkpoint`` on ``frame`` and keep its highest-scoring detection (of ``obj_id`` when given).

    Raises:
        InputError: (naming the checkpoint) no detection, or an unusable detected pose.
    """
    from ..model.predict import load_model, predict_frame

    net = load_model(checkpoint, device)
    dets = predict_frame(net, frame, [obj_id] if obj_id is not None else None)
    if not dets:
        wanted = f" {obj_id}" if obj_id is not None else ""
        raise InputError(checkpoint, f"the network detects no object{wanted} in {frame.source}")
    best = max(dets, key=lambda d: d.score)
    return NetworkInitialPose(best.pose.check(checkpoint), best.mask, best.obj_id, float(best.score))


def predict_initial_poses(checkpoint: str | Path, ds: BopDataset, out_dir: str | Path,
                          scene_ids: Sequence[int] | None = None, obj_ids: Sequence[int] | None = None,
                          device: str = "cpu", progress: bool = True) -> tuple[Path, Path, dict | None]:
    """Run the pose network over the dataset once: ``out_dir/results.csv`` (initial poses, BOP results) and
    ``out_dir/mask_pred/`` (its visible masks, a mask folder for :func:`poserefine.runs.batch.plan_batch`).

    An existing ``results.csv`` is kept (a rerun of the batch reuses it). Returns the CSV, the mask folder and the
    prediction summary (None when the CSV was already there).
    """
    from ..model.predict import predict_dataset

    out = Path(out_dir)
    csv_path, mask_dir = out / "results.csv", out / "mask_pred"
    if csv_path.exists():
        return csv_path, mask_dir, None
    bar = None
    if progress:
        import sys

        from tqdm import tqdm

        bar = tqdm(total=len(list(ds.frames(scene_ids))), desc="network", unit="img", file=sys.stderr)
    try:
        summary = predict_dataset(checkpoint, ds, out, scene_ids=scene_ids, obj_ids=obj_ids, device=device,
                                  on_image=None if bar is None else (lambda s, i: bar.update(1)))
    finally:
        if bar is not None:
            bar.close()
    return csv_path, mask_dir, summary


def folder_initial_poses(ds: BopDataset) -> Path | None:
    """A plain folder's own initial poses, ``FOLDER/init.csv``, when it has them (None otherwise, and for BOP)."""
    if isinstance(ds, FolderDataset) and (ds.root / "init.csv").exists():
        return ds.root / "init.csv"
    return None
