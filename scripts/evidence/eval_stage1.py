"""Held-out metrics of a stage-1 checkpoint and of an untrained network of the same config.

    python scripts/evidence/eval_stage1.py ROOT OBJ_ID CKPT SPLIT [SPLIT...]

prints ADD(-S) recall, detection recall, median rotation / translation errors and mask IoU of the trained network on
each split (up to 100 images) and of a randomly initialised one (seed 0) on the first, and writes them to
``CKPT.eval.json``.
"""

from __future__ import annotations

import argparse
import json

import torch

from poserefine.data.loading import open_pose_dataset
from poserefine.eval.network_eval import evaluate_network
from poserefine.model import NetworkConfig, Self6DNet, load_model
from poserefine.model.checkpoint import read_checkpoint


def evaluate_stage1(root: str, obj_id: int, ckpt: str, splits: list[str], max_images: int = 100) -> dict:
    """``{"trained/<split>": metrics, ..., "untrained/<first split>": metrics}``, also written to ``CKPT.eval.json``."""
    doc = read_checkpoint(ckpt)
    net = load_model(ckpt)
    size = None if net.config.input_size is None else tuple(net.config.input_size)
    out = {}
    for split in splits:
        ds = open_pose_dataset(root, split, [obj_id], size)
        out[f"trained/{split}"] = evaluate_network(net, ds, net.objects, max_images=max_images)
        print("trained", split, out[f"trained/{split}"], flush=True)
    cfg = NetworkConfig.from_dict(doc["config"])
    cfg.pretrained = False
    torch.manual_seed(0)
    raw = Self6DNet(cfg, allow_download=False)
    raw.objects = net.objects
    raw.eval()
    ds = open_pose_dataset(root, splits[0], [obj_id], size)
    out[f"untrained/{splits[0]}"] = evaluate_network(raw, ds, net.objects, max_images=max_images)
    print("untrained", splits[0], out[f"untrained/{splits[0]}"], flush=True)
    with open(ckpt + ".eval.json", "w") as f:
        json.dump(out, f, indent=1)
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("root")
    ap.add_argument("obj_id", type=int)
    ap.add_argument("ckpt")
    ap.add_argument("splits", nargs="+")
    args = ap.parse_args(argv)
    return evaluate_stage1(args.root, args.obj_id, args.ckpt, args.splits)


if __name__ == "__main__":
    main()
