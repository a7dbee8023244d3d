"""Training datasets: the real sample split, a fake BOP train_pbr (JPEG), resizing (K scaled), collation, and the
unlabelled frames never touching ground-truth files."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
import torch

from poserefine.io.mesh import load_mesh
from poserefine.data.datasets import PoseDataset, UnlabeledFrames, collate_pose_batch
from tests.conftest import FOAM_BRICK, YCBV

SCENE = YCBV / "test" / "000001"


def _project(K: np.ndarray, R: np.ndarray, t: np.ndarray, pts: np.ndarray) -> np.ndarray:
    X = pts @ R.T + t
    x = X @ K.T
    return x[:, :2] / x[:, 2:]


def test_real_split_items_match_the_files():
    ds = PoseDataset(YCBV, split="test")
    assert len(ds) == 1
    it = ds[0]
    assert it["image"].shape == (3, 480, 640) and it["image"].dtype == torch.float32
    assert 0.0 <= float(it["image"].min()) and float(it["image"].max()) <= 1.0
    assert it["obj_ids"].tolist() == [8, 14, 21]
    gt = json.loads((SCENE / "scene_gt.json").read_text())["1"][2]
    assert it["t"][2].numpy() == pytest.approx(np.asarray(gt["cam_t_m2c"]) / 1000.0, abs=1e-6)
    assert it["R"][2].numpy().reshape(-1) == pytest.approx(np.asarray(gt["cam_R_m2c"]), abs=1e-6)
    info = json.loads((SCENE / "scene_gt_info.json").read_text())["1"]
    for k in range(3):
        x, y, w, h = info[k]["bbox_visib"]  # bop_toolkit's calc_2d_bbox: w = x_max - x_min
        assert it["boxes"][k].tolist() == [x, y, x + w + 1, y + h + 1]
        assert int(it["masks"][k].sum()) == info[k]["px_count_visib"]
    # depth in metres: 0.1 mm per unit in this sample
    raw = cv2.imread(str(SCENE / "depth" / "000001.png"), cv2.IMREAD_UNCHANGED)
    assert float(it["depth"][240, 320]) == pytest.approx(raw[240, 320] * 1e-4, rel=1e-6)
    assert (it["scene_id"], it["im_id"]) == (1, 1)
    assert [int(i) for i in PoseDataset(YCBV, split="test", obj_ids=[21])[0]["obj_ids"]] == [21]
    # visibility threshold: the 78% visible box (obj 14) goes at 0.8
    assert PoseDataset(YCBV, split="test", min_visib_fract=0.8)[0]["obj_ids"].tolist() == [8, 21]


def test_resize_scales_K_consistently_with_the_image():
    full = PoseDataset(YCBV, split="test", obj_ids=[FOAM_BRICK])[0]
    small = PoseDataset(YCBV, split="test", obj_ids=[FOAM_BRICK], size=(320, 240))[0]
    assert small["image"].shape == (3, 240, 320) and small["masks"].shape == (1, 240, 320)
    pts = load_mesh(YCBV / "models" / "obj_000021.ply", units="mm").sample_points(500, seed=1).astype(np.float64)
    R, t = full["R"][0].double().numpy(), full["t"][0].double().numpy()
    uv_full = _project(full["K"].double().numpy(), R, t, pts)
    uv_small = _project(small["K"].double().numpy(), R, t, pts)
    assert np.abs(uv_small - uv_full * 0.5).max() < 1e-3  # pixel-corner convention: x -> x * W / W0
    # the projected model points fall in the resized visible mask (the brick is ~99% visible)
    m = small["masks"][0].numpy()
    u, v = np.floor(uv_small).astype(int).T
    assert m[v, u].mean() > 0.95
    # a non-uniform resize scales fx and cx, fy and cy separately
    K2 = PoseDataset(YCBV, split="test", size=(480, 480))[0]["K"].double().numpy()
    K0 = full["K"].double().numpy()
    assert K2[0, 0] == pytest.approx(K0[0, 0] * 0.75) and K2[1, 2] == pytest.approx(K0[1, 2])


def _fake_train_pbr(root):
    """A BOP train_pbr split: JPEG rgb, depth, scene_gt(_info), mask_visib (two images of the sample frame)."""
    scene = root / "train_pbr" / "000000"
    for d in ("rgb", "depth", "mask", "mask_visib"):
        (scene / d).mkdir(parents=True)
    rgb = cv2.imread(str(SCENE / "rgb" / "000001.png"))
    cam = json.loads((SCENE / "scene_camera.json").read_text())["1"]
    gt = json.loads((SCENE / "scene_gt.json").read_text())["1"]
    info = json.loads((SCENE / "scene_gt_info.json").read_text())["1"]
    for im in (0, 1):
        cv2.imwrite(str(scene / "rgb" / f"{im:06d}.jpg"), rgb)
        shutil.copy(SCENE / "depth" / "000001.png", scene / "depth" / f"{im:06d}.png")
        for k in range(3):
            for d in ("mask", "mask_visib"):
                shutil.copy(SCENE / d / f"000001_{k:06d}.png", scene / d / f"{im:06d}_{k:06d}.png")
    (scene / "scene_camera.json").write_text(json.dumps({"0": cam, "1": cam}))
    (scene / "scene_gt.json").write_text(json.dumps({"0": gt, "1": gt}))
    (scene / "scene_gt_info.json").write_text(json.dumps({"0": info, "1": info}))
    return scene


def test_train_pbr_jpeg_split_and_collate(tmp_path):
    _fake_train_pbr(tmp_path)
    ds = PoseDataset(tmp_path, split="train_pbr", size=(320, 240))
    assert len(ds) == 2
    batch = collate_pose_batch([ds[0], ds[1]])
    assert batch["image"].shape == (2, 3, 240, 320) and batch["K"].shape == (2, 3, 3)
    assert batch["depth"].shape == (2, 240, 320)
    assert batch["im_id"].tolist() == [0, 1] and batch["scene_id"].tolist() == [0, 0]
    assert isinstance(batch["boxes"], list) and batch["boxes"][1].shape == (3, 4)
    assert batch["masks"][0].dtype == torch.bool
    # JPEG: the image is close to the PNG it was made from, not equal
    ref = PoseDataset(YCBV, split="test", size=(320, 240))[0]["image"]
    diff = (batch["image"][0] - ref).abs().mean()
    assert 0 < float(diff) < 0.02


def test_augment_is_seeded_by_index_and_epoch():
    aug = lambda img, rng: img * rng.uniform(0.5, 1.0)  # noqa: E731
    ds = PoseDataset(YCBV, split="test", size=(64, 48), augment=aug, seed=3)
    a, b = ds[0]["image"], ds[0]["image"]
    assert torch.equal(a, b)
    ds.set_epoch(1)
    assert not torch.equal(a, ds[0]["image"])


def test_unlabeled_frames_never_read_ground_truth(tmp_path):
    scene = _fake_train_pbr(tmp_path)
    for name in ("scene_gt.json", "scene_gt_info.json"):
        (scene / name).write_text("not json")  # reading these would raise
    shutil.rmtree(scene / "mask_visib")
    shutil.rmtree(scene / "mask")
    frames = UnlabeledFrames(tmp_path, "train_pbr", size=(160, 120))
    assert len(frames) == 2
    it = frames[1]
    assert set(it) == {"image", "depth", "K", "scene_id", "im_id"}
    assert it["image"].shape == (3, 120, 160) and it["depth"].shape == (120, 160)
    assert float(it["depth"].max()) > 0.5
    assert float(it["K"][0, 0]) == pytest.approx(1066.778 / 4, rel=1e-6)
    b = collate_pose_batch([frames[0], it])
    assert b["image"].shape == (2, 3, 120, 160)
