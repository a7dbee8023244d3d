"""Shared fixtures: the bundled real sample (samples/), never ../shared."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SAMPLES = REPO / "samples"
YCBV = SAMPLES / "ycbv-real"
LMO = SAMPLES / "lmo-unlabeled"
FOAM_BRICK = 21


@pytest.fixture(scope="session")
def ycbv_root() -> Path:
    return YCBV


@pytest.fixture(scope="session")
def ycbv():
    from poserefine.io.bop import BopDataset

    return BopDataset(YCBV, symmetric_obj_ids=(14, 21))


@pytest.fixture(scope="session", autouse=True)
def one_torch_thread():
    """One torch thread: these small ops gain little from a second one, and two spinning OpenMP threads on a busy
    2-core machine are 30x slower (measured in benchmarks/render.py's notes)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def make_folder(tmp_path: Path, with_camera: bool = True, with_models: bool = True, name: str = "frame_000007") -> Path:
    """A plain folder of frames (``rgb/NAME.png``, ``depth/NAME.png``, optionally ``camera.json`` and ``models/``) made
    from the sample's RGB-D frame."""
    src = YCBV / "test" / "000001"
    root = tmp_path / "frames"
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    shutil.copy(src / "rgb" / "000001.png", root / "rgb" / f"{name}.png")
    shutil.copy(src / "depth" / "000001.png", root / "depth" / f"{name}.png")
    if with_camera:
        cam = json.loads((src / "scene_camera.json").read_text())["1"]
        (root / "camera.json").write_text(json.dumps({"cam_K": cam["cam_K"], "depth_scale": cam["depth_scale"]}))
    if with_models:
        (root / "models").mkdir()
        shutil.copy(YCBV / "models" / f"obj_{FOAM_BRICK:06d}.ply", root / "models")
    return root
