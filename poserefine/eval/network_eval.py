"""Held-out evaluation of the stage-1 network: ADD(-S) recall at 0.1 d, rotation/translation errors, mask IoU.

Every ground-truth instance of a known object is matched with the network's best detection of that object in its
image (a missed object counts as wrong, with IoU 0). Poses are model-to-camera, metres.
"""

from __future__ import annotations

import numpy as np
from torch.utils.data import Dataset

from .metrics import add_or_adds_error, is_correct_add, rotation_error_deg, translation_error
from ..model.checkpoint import ObjectSet
from ..model.network import Self6DNet
from ..model.predict import predict_images

__all__ = ["evaluate"]


def evaluate(net: Self6DNet, dataset: Dataset, objects: ObjectSet, device="cpu", max_images: int | None = None,
             score_threshold: float = 0.05) -> dict[str, float]:
    """Metrics over (up to ``max_images``) images of ``dataset`` (items as ``PoseDataset``'s).

    Returns ``add_recall`` (fraction with ADD(-S) < 0.1 diameter), ``det_recall`` (fraction detected),
    ``rot_err_deg`` and ``trans_err_cm`` (medians over detected instances; NaN when none), ``mask_iou`` (mean).
    """
    n = len(dataset) if max_images is None else min(len(dataset), max_images)
    index = {o: i for i, o in enumerate(objects.obj_ids)}
    correct, detected, ious, rot, tra = [], [], [], [], []
    for i in range(n):
        item = dataset[i]
        dets = predict_images(net, item["image"][None].to(device), item["K"][None].to(device), score_threshold=score_threshold)[0]
        best = {}
        for d in dets:
            best.setdefault(d.obj_id, d)
        for j, obj in enumerate(item["obj_ids"].tolist()):
            if obj not in index or not item["masks"][j].any():
                continue
            c = index[obj]
            gt_mask = item["masks"][j].numpy()
            d = best.get(obj)
            if d is None:
                correct.append(False)
                detected.append(False)
                ious.append(0.0)
                continue
            R_g, t_g = item["R"][j].double().numpy(), item["t"][j].double().numpy()
            err = add_or_adds_error(d.pose.R, d.pose.t, R_g, t_g, objects.points[c], objects.symmetric[c])
            correct.append(is_correct_add(err, objects.diameters[c]))
            detected.append(True)
            rot.append(rotation_error_deg(d.pose.R, R_g))
            tra.append(translation_error(d.pose.t, t_g) * 100)
            union = np.logical_or(d.mask, gt_mask).sum()
            ious.append(float(np.logical_and(d.mask, gt_mask).sum() / union) if union else 0.0)
    med = lambda v: float(np.median(v)) if v else float("nan")  # noqa: E731
    mean = lambda v: float(np.mean(v)) if v else 0.0  # noqa: E731
    return {"add_recall": mean(correct), "det_recall": mean(detected), "rot_err_deg": med(rot),
            "trans_err_cm": med(tra), "mask_iou": mean(ious)}
