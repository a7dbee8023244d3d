"""Held-out metrics of a stage-1 checkpoint and of an untrained network of the same config.

``python docs/evidence/network/eval_stage1.py ROOT OBJ_ID CKPT SPLIT [SPLIT...]`` prints ADD(-S) recall, detection
recall, median rotation / translation errors and mask IoU of the trained network on each split (up to 100 images)
and of a randomly initialised one (seed 0) on the first, and writes them to ``CKPT.eval.json``.
"""

import json
import sys

import torch

from poserefine.model import NetworkConfig, Self6DNet, load_model
from poserefine.model.checkpoint import read_checkpoint
from poserefine.data.loading import open_pose_dataset
from poserefine.eval.network_eval import evaluate


def main(root: str, obj_id: int, ckpt: str, splits: list[str]) -> dict:
    doc = read_checkpoint(ckpt)
    net = load_model(ckpt)
    size = None if net.config.input_size is None else tuple(net.config.input_size)
    out = {}
    for split in splits:
        ds = open_pose_dataset(root, split, [obj_id], size)
        out[f"trained/{split}"] = evaluate(net, ds, net.objects, max_images=100)
        print("trained", split, out[f"trained/{split}"], flush=True)
    cfg = NetworkConfig.from_dict(doc["config"])
    cfg.pretrained = False
    torch.manual_seed(0)
    raw = Self6DNet(cfg, allow_download=False)
    raw.objects = net.objects
    raw.eval()
    ds = open_pose_dataset(root, splits[0], [obj_id], size)
    out[f"untrained/{splits[0]}"] = evaluate(raw, ds, net.objects, max_images=100)
    print("untrained", splits[0], out[f"untrained/{splits[0]}"], flush=True)
    with open(ckpt + ".eval.json", "w") as f:
        json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4:])
