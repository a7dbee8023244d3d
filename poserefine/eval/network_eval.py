"""Held-out evaluation of the pose network: ADD(-S) recall at 0.1 d, rotation/translation errors, mask IoU.

Every ground-truth instance of a known object is matched with the network's best detection of that object in its
image (a missed object counts as wrong, with IoU 0). The pose errors are the BOP evaluation's
(:func:`poserefine.eval.evaluation.score_estimate` on an :class:`~poserefine.eval.evaluation.InstanceResult`); the
mask IoU is this module's own. Poses are model-to-camera, metres.
"""

from __future__ import annotations

import numpy as np
from torch.utils.data import Dataset

from .evaluation import InstanceResult, score_estimate
from .metrics import add_or_adds_error
from ..model.checkpoint import ObjectSet
from ..model.network import Self6DNet
from ..model.predict import Detection, predict_images

__all__ = ["evaluate_network"]


def evaluate_network(net: Self6DNet, dataset: Dataset, objects: ObjectSet, device="cpu", max_images: int | None = None,
                     score_threshold: float = 0.05) -> dict[str, float]:
    """Metrics of the network ``net`` over (up to ``max_images``) images of ``dataset`` (items as ``PoseDataset``'s).

    Returns ``add_recall`` (fraction with ADD(-S) < 0.1 diameter), ``det_recall`` (fraction detected),
    ``rot_err_deg`` and ``trans_err_cm`` (medians over detected instances; NaN when none), ``mask_iou`` (mean).
    """
    n = len(dataset) if max_images is None else min(len(dataset), max_images)
    index = {o: i for i, o in enumerate(objects.obj_ids)}
    results: list[InstanceResult] = []
    ious: list[float] = []
    for i in range(n):
        item = dataset[i]
        dets = predict_images(net, item["image"][None].to(device), item["K"][None].to(device), score_threshold=score_threshold)[0]
        best: dict[int, Detection] = {}
        for d in dets:  # detections come sorted by score: the first of an object is its best
            best.setdefault(d.obj_id, d)
        for j, obj in enumerate(item["obj_ids"].tolist()):
            if obj not in index or not item["masks"][j].any():
                continue
            res, iou = _score_instance(item, i, j, best.get(obj), objects, index[obj])
            results.append(res)
            ious.append(iou)
    found = [r for r in results if r.found]
    med = lambda v: float(np.median(v)) if v else float("nan")  # noqa: E731
    mean = lambda v: float(np.mean(v)) if v else 0.0  # noqa: E731
    return {"add_recall": mean([r.correct_add for r in results]), "det_recall": mean([r.found for r in results]),
            "rot_err_deg": med([r.rot_err_deg for r in found]), "trans_err_cm": med([r.trans_err * 100 for r in found]),
            "mask_iou": mean(ious)}


def _score_instance(item: dict, i: int, j: int, det: Detection | None, objects: ObjectSet, c: int
                    ) -> tuple[InstanceResult, float]:
    """Errors of instance ``j`` of dataset item ``i`` (class ``c``) against the detection ``det`` (None: missed),
    and the mask IoU (0 when missed)."""
    res = InstanceResult(int(item.get("scene_id", 0)), int(item.get("im_id", i)), j, objects.obj_ids[c],
                         objects.symmetric[c], objects.diameters[c], False)
    if det is None:
        return res, 0.0
    R_g, t_g = item["R"][j].double().numpy(), item["t"][j].double().numpy()
    add = add_or_adds_error(det.pose.R, det.pose.t, R_g, t_g, objects.points[c], objects.symmetric[c])
    score_estimate(res, det.pose.R, det.pose.t, R_g, t_g, add)
    return res, mask_iou(det.mask, item["masks"][j].numpy())


def mask_iou(pred: np.ndarray, gt: np.ndarray) -> float:
    """Intersection over union of two ``(H, W)`` bool masks (0 when both are empty)."""
    union = np.logical_or(pred, gt).sum()
    return float(np.logical_and(pred, gt).sum() / union) if union else 0.0
