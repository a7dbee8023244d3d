"""Checkpoints of the stage-1 network: weights plus everything needed to use them without the dataset.

A checkpoint is a ``torch.save`` dict: ``format``, ``config`` (:class:`NetworkConfig` as a dict), ``state_dict``,
``objects`` (:class:`ObjectSet` as a dict: ids, diameters and model points in metres, symmetry transforms, ADD-S
flags) and ``train`` (epoch, step, optimiser state, training config and curves; absent in exported models).
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from ..errors import InputError, require_file
from ..io.files import atomic_write
from .loss import symmetry_transforms
from .network import NetworkConfig, Self6DNet

__all__ = ["ObjectSet", "save_checkpoint", "read_checkpoint", "load_model", "FORMAT"]

FORMAT = "poserefine-self6d-stage1/1"


@dataclass
class ObjectSet:
    """The objects a network knows, class index = position.

    Attributes:
        obj_ids: BOP ids; diameters: metres; points: ``(C, P, 3)`` model points in metres (surface samples);
        symmetries: per class ``(S, 4, 4)`` model-frame symmetry transforms, identity first (metres);
        symmetric: per class, evaluate with ADD-S.
    """

    obj_ids: list[int]
    diameters: list[float]
    points: np.ndarray
    symmetries: list[np.ndarray]
    symmetric: list[bool]

    @classmethod
    def from_bop(cls, root: str | Path, obj_ids: Sequence[int] | None = None, split: str = "test", n_points: int = 500,
                 symmetric_obj_ids: Sequence[int] = (), seed: int = 0) -> "ObjectSet":
        """Objects of a BOP root (``models/``); all of models_info.json when ``obj_ids`` is None."""
        from ..io.bop import BopDataset

        ds = BopDataset(root, split=split, symmetric_obj_ids=symmetric_obj_ids)
        ids = sorted(ds.objects) if obj_ids is None else [int(i) for i in obj_ids]
        infos = [ds.object_info(i) for i in ids]
        pts = np.stack([ds.mesh(i).sample_points(n_points, seed=seed) for i in ids]).astype(np.float32)
        syms = [symmetry_transforms(o.symmetries_discrete, o.symmetries_continuous).astype(np.float32) for o in infos]
        return cls(ids, [o.diameter for o in infos], pts, syms, [ds.is_symmetric(i) for i in ids])

    def to_dict(self) -> dict:
        return {"obj_ids": list(self.obj_ids), "diameters": list(self.diameters), "points": np.asarray(self.points),
                "symmetries": [np.asarray(s) for s in self.symmetries], "symmetric": list(self.symmetric)}

    @classmethod
    def from_dict(cls, d: dict) -> "ObjectSet":
        return cls([int(i) for i in d["obj_ids"]], [float(x) for x in d["diameters"]], np.asarray(d["points"], np.float32),
                   [np.asarray(s, np.float32) for s in d["symmetries"]], [bool(s) for s in d["symmetric"]])


def save_checkpoint(path: str | Path, network: Self6DNet, objects: ObjectSet, train_state: dict | None = None) -> Path:
    """Write a checkpoint atomically (a killed run never leaves a half-written one)."""
    net = getattr(network, "module", network)  # unwrap DDP
    doc = {"format": FORMAT, "config": net.config.to_dict(), "state_dict": net.state_dict(), "objects": objects.to_dict()}
    if train_state is not None:
        doc["train"] = train_state
    buf = io.BytesIO()
    torch.save(doc, buf)
    return atomic_write(path, lambda p: p.write_bytes(buf.getvalue()))


def read_checkpoint(path: str | Path) -> dict:
    """The checkpoint dict (tensors on the CPU); :class:`InputError` when it is not a stage-1 checkpoint."""
    path = require_file(path, "model checkpoint")
    try:
        doc = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise InputError(path, f"cannot read the checkpoint ({type(exc).__name__}: {exc})") from exc
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise InputError(path, f"not a poserefine stage-1 checkpoint (expected format {FORMAT!r})")
    return doc


def network_from_checkpoint(doc: dict, device: str | torch.device = "cpu") -> Self6DNet:
    cfg = NetworkConfig.from_dict(doc["config"])
    cfg.pretrained = False  # the weights come from the checkpoint, never from the hub
    net = Self6DNet(cfg)
    net.load_state_dict(doc["state_dict"])
    net.objects = ObjectSet.from_dict(doc["objects"])
    return net.to(device)


def load_model(path: str | Path, device: str | torch.device = "cpu") -> Self6DNet:
    """The network of a checkpoint, in eval mode on ``device``, with its :class:`ObjectSet` as ``.objects``."""
    return network_from_checkpoint(read_checkpoint(path), device).eval()
