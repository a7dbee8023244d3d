"""The bundled-sample demo: the foam brick of the YCB-Video sample frame from a documented perturbed initial pose."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..io.bop import BopDataset, PoseEstimate, write_results_csv
from ..errors import InputError
from ..geometry.pose import Pose, perturb_pose

DEMO_OBJ_ID = 21  # the foam brick: the one textured model of the sample
DEMO_SEED = 0
DEMO_ROT_DEG = 15.0
DEMO_TRANS_M = 0.02


def default_sample_root() -> Path:
    """``samples/ycbv-real`` of the source checkout (the package is installed from a clone), else of the cwd."""
    for base in (Path(__file__).resolve().parents[1], Path.cwd()):
        root = base / "samples" / "ycbv-real"
        if root.is_dir():
            return root
    raise InputError("samples/ycbv-real", "bundled sample not found; run from the poserefine checkout or pass --sample")


@dataclass
class DemoCase:
    dataset: BopDataset
    gt: Pose
    init: Pose
    init_csv: Path


def demo_initial_pose(gt: Pose) -> Pose:
    """The demo's initial pose: the ground truth turned by 15 deg about a random axis and moved by 2 cm (seed 0)."""
    return perturb_pose(gt, np.random.default_rng(DEMO_SEED), (DEMO_ROT_DEG, DEMO_ROT_DEG), (DEMO_TRANS_M, DEMO_TRANS_M))


def prepare_demo(out_dir: Path, sample_root: Path | None = None) -> DemoCase:
    """Load the sample, build the perturbed initial pose and write it as ``out_dir/init.csv`` (BOP results)."""
    ds = BopDataset(sample_root or default_sample_root(), symmetric_obj_ids=(14, 21))
    inst = next(i for i in ds.instances(1, 1) if i.obj_id == DEMO_OBJ_ID)
    init = demo_initial_pose(inst.pose)
    init_csv = Path(out_dir) / "init.csv"
    write_results_csv(init_csv, [PoseEstimate(inst.scene_id, inst.im_id, inst.obj_id, init, score=1.0, time=-1)])
    return DemoCase(ds, inst.pose, init, init_csv)
