"""Shared pieces of the network evidence scripts (``scripts/evidence/*.py``, run by ``scripts/evidence/run.sh``).

Poses are model-to-camera, metres, OpenCV camera (x right, y down, z forward).
"""

from __future__ import annotations

import torch
from torch import nn

from poserefine.data.loading import open_pose_dataset
from poserefine.model import load_model
from poserefine.model.predict import Detection, predict_images

DEFAULT_SCORE_THRESHOLD = 0.05  # the threshold every evidence run used


class FixedPose(nn.Module):
    """Stands in for the student network of stage 2: returns the given pose ``R`` ``(1, 3, 3)``, ``t`` ``(1, 3)``
    (metres) for the one detection, so L_self can be measured (and differentiated) at any pose."""

    def __init__(self, R: torch.Tensor, t: torch.Tensor):
        super().__init__()
        self.R, self.t, self.branches = R, t, nn.Linear(1, 1)

    def label_of(self, ids: torch.Tensor) -> torch.Tensor:
        return ids * 0

    def forward(self, images, K, rois, labels) -> dict[str, torch.Tensor]:
        return {"R": self.R, "t": self.t}


def open_stage1(root: str, split: str, checkpoint: str):
    """The network of ``checkpoint`` (eval mode), its first object id, and the pose dataset of ``root/split`` at the
    network's input size (items as ``poserefine.data.datasets.PoseDataset``'s)."""
    net = load_model(checkpoint).eval()
    obj = net.objects.obj_ids[0]
    size = None if net.config.input_size is None else tuple(net.config.input_size)
    return net, obj, open_pose_dataset(root, split, [obj], size)


def first_detection(net: nn.Module, item: dict, obj_id: int, score_threshold: float) -> Detection | None:
    """The network's best detection of ``obj_id`` in one dataset item, or None."""
    dets = predict_images(net, item["image"][None], item["K"][None], score_threshold=score_threshold,
                          max_per_object=1)[0]
    return next((d for d in dets if d.obj_id == obj_id), None)


def detected_frames(net: nn.Module, obj_id: int, dataset, n_frames: int, score_threshold: float):
    """``(index, item, detection)`` for each of the first ``n_frames`` items in which the network detects the object
    (frames without a detection are skipped)."""
    for i in range(min(n_frames, len(dataset))):
        item = dataset[i]
        d = first_detection(net, item, obj_id, score_threshold)
        if d is not None:
            yield i, item, d


def add_score_threshold(parser) -> None:
    parser.add_argument("--score-threshold", type=float, default=DEFAULT_SCORE_THRESHOLD,
                        help="Minimum detection score (default %(default)s, as in every evidence run).")


def stage1_frames_parser(doc: str, *middle: tuple[str, str]):
    """The command line ``DATA SPLIT STAGE1.pt N_FRAMES [middle...] OUT.json [--score-threshold]`` of the scripts
    that measure a stage-1 network frame by frame; ``middle`` holds ``(name, help)`` of extra positionals."""
    import argparse

    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    for name in ("root", "split", "checkpoint"):
        ap.add_argument(name)
    ap.add_argument("n_frames", type=int)
    for name, text in middle:
        ap.add_argument(name, help=text)
    ap.add_argument("out")
    add_score_threshold(ap)
    return ap
