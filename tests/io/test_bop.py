"""The BOP dataset reader, and a check that the bundled sample's ground truth is right."""

import json
import shutil

import cv2
import numpy as np
import pytest
import torch

from poserefine.io.bop import BopDataset, parse_symmetric_spec
from poserefine.errors import InputError
from poserefine.geometry.pose import Pose
from poserefine.geometry import backproject_depth, project_points, transform_points
from tests.conftest import FOAM_BRICK, YCBV


def test_sample_dataset_structure(ycbv):
    assert ycbv.scene_ids() == [1]
    assert [(f.scene_id, f.im_id) for f in ycbv.frames()] == [(1, 1)]
    insts = ycbv.instances(1, 1)
    assert [i.obj_id for i in insts] == [8, 14, 21]
    brick = insts[2]
    # scene_gt.json t is in mm; the library holds metres
    assert brick.pose.t == pytest.approx([0.0714969935716084, 0.033519680392679895, 0.5402830720546144])
    assert brick.mask_visib_path.name == "000001_000002.png"
    assert brick.visib_fract == pytest.approx(0.993941569806579)
    assert ycbv.object_info(21).diameter == pytest.approx(0.102964095)
    assert ycbv.is_symmetric(21) and not ycbv.is_symmetric(8)


def test_frame_without_depth_when_asked(ycbv):
    assert ycbv.load_frame(1, 1, with_depth=False).depth is None
    assert ycbv.load_frame(1, 1).depth.shape == (480, 640)


def _silhouette(mesh, pose: Pose, K: np.ndarray, shape) -> np.ndarray:
    """Independent silhouette by polygon filling of every projected face (cv2), pixel-centre sampling."""
    pts = transform_points(torch.from_numpy(pose.R), torch.from_numpy(pose.t), torch.from_numpy(mesh.vertices).double())
    uv = project_points(pts, torch.from_numpy(K)).numpy()
    # cv2 samples integer coordinates; ours are pixel centres at +0.5: shift, then 4 fractional bits
    tris = np.round((uv[mesh.faces] - 0.5) * 16).astype(np.int32)
    out = np.zeros(shape, np.uint8)
    cv2.fillPoly(out, list(tris), 1, lineType=cv2.LINE_8, shift=4)
    return out.astype(bool)


def test_gt_pose_projects_onto_visible_mask(ycbv):
    frame = ycbv.load_frame(1, 1)
    inst = ycbv.instances(1, 1)[2]
    sil = _silhouette(ycbv.mesh(FOAM_BRICK), inst.pose, frame.K, frame.depth.shape)
    visib = ycbv.load_mask_visib(inst, frame.depth.shape)
    iou = (sil & visib).sum() / (sil | visib).sum()
    assert iou >= 0.9, iou
    # and a pose 2 cm off does not
    off = Pose(inst.pose.R, inst.pose.t + [0.02, 0, 0])
    sil_off = _silhouette(ycbv.mesh(FOAM_BRICK), off, frame.K, frame.depth.shape)
    assert (sil_off & visib).sum() / (sil_off | visib).sum() < 0.7


@pytest.mark.parametrize("gt_idx", [0, 1, 2])
def test_depth_inside_mask_lies_on_posed_model(ycbv, gt_idx):
    import open3d as o3d

    frame = ycbv.load_frame(1, 1)
    inst = ycbv.instances(1, 1)[gt_idx]
    mesh = ycbv.mesh(inst.obj_id)
    visib = ycbv.load_mask_visib(inst, frame.depth.shape)
    pts = backproject_depth(torch.from_numpy(frame.depth), torch.from_numpy(frame.K).float(), torch.from_numpy(visib))
    posed = (mesh.vertices.astype(np.float64) @ inst.pose.R.T + inst.pose.t).astype(np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(posed), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    dist = scene.compute_distance(o3d.core.Tensor(pts.numpy().astype(np.float32))).numpy()
    assert len(dist) > 10000
    assert np.median(dist) < 0.005, np.median(dist)
    # the same check fails for a pose 1 cm further away: the test can tell
    far = (mesh.vertices.astype(np.float64) @ inst.pose.R.T + inst.pose.t + [0, 0, 0.01]).astype(np.float32)
    scene_far = o3d.t.geometry.RaycastingScene()
    scene_far.add_triangles(o3d.core.Tensor(far), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    assert np.median(scene_far.compute_distance(o3d.core.Tensor(pts.numpy().astype(np.float32))).numpy()) > 0.005


def test_malformed_scene_gt_names_the_file(tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(YCBV, root, ignore=shutil.ignore_patterns("models_textured"))
    gt = root / "test" / "000001" / "scene_gt.json"
    gt.chmod(0o644)
    gt.write_text('{"1": [{"obj_id": 8, "cam_R_m2c": [1, 0, 0]')
    with pytest.raises(InputError, match="malformed scene_gt.json") as err:
        BopDataset(root).instances(1, 1)
    assert str(gt) in str(err.value)
    gt.write_text(json.dumps({"1": [{"obj_id": 8, "cam_R_m2c": [1, 0, 0], "cam_t_m2c": [0, 0, 1]}]}))
    with pytest.raises(InputError, match="image 1, entry 0: cam_R_m2c needs 9 numbers"):
        BopDataset(root).instances(1, 1)
    gt.write_text(json.dumps({"1": [{"cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [0, 0, 1]}]}))
    with pytest.raises(InputError, match="missing or malformed field"):
        BopDataset(root).instances(1, 1)


def test_missing_split_and_root(tmp_path):
    with pytest.raises(InputError, match="dataset root not found"):
        BopDataset(tmp_path / "nope")
    with pytest.raises(InputError, match="split 'val' not found"):
        BopDataset(YCBV, split="val")


def test_symmetric_spec():
    assert parse_symmetric_spec("auto", YCBV)[0] == (1, 13, 14, 16, 18, 19, 20, 21)
    assert parse_symmetric_spec("lmo", None)[0] == (10, 11)
    assert parse_symmetric_spec("3,4", None)[0] == (3, 4)
    assert parse_symmetric_spec("none", YCBV)[0] == ()
    with pytest.raises(InputError, match="expected ids like 13,21") as err:
        parse_symmetric_spec("abc", None)
    assert err.value.source == "symmetric"  # the parameter's name, which the CLI shows as its flag
