"""FolderDataset: a plain rgb/depth/camera.json/models folder reads like the BOP frame it was made from."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import FOAM_BRICK, YCBV, make_folder
from poserefine.io.bop import BopDataset
from poserefine.errors import InputError
from poserefine.io.folder import FolderDataset, open_dataset


def test_folder_frame_equals_bop_frame(tmp_path):
    root = make_folder(tmp_path)
    ds = open_dataset(root)
    assert isinstance(ds, FolderDataset)
    assert [(f.scene_id, f.im_id) for f in ds.frames()] == [(0, 7)]
    frame = ds.load_frame(0, 7)
    ref = BopDataset(YCBV).load_frame(1, 1)
    np.testing.assert_array_equal(frame.rgb, ref.rgb)
    np.testing.assert_array_equal(frame.depth, ref.depth)  # metres, same depth_scale
    np.testing.assert_array_equal(frame.K, ref.K)
    # without models_info the diameter comes from the mesh itself, within 1 % of models_info
    bop_d = BopDataset(YCBV).object_info(FOAM_BRICK).diameter
    assert ds.object_info(FOAM_BRICK).diameter == pytest.approx(bop_d, rel=0.01)
    assert ds.instances(0, 7) == [] and not ds.has_gt(0)


def test_folder_K_and_model_given_directly(tmp_path):
    root = make_folder(tmp_path, with_camera=False, with_models=False)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    ds = FolderDataset(root, K=K, depth_scale=0.1, model_paths={5: YCBV / "models" / f"obj_{FOAM_BRICK:06d}.ply"})
    frame = ds.load_frame(0, 7)
    np.testing.assert_array_equal(frame.K, K)
    ref = BopDataset(YCBV).load_frame(1, 1)
    np.testing.assert_allclose(frame.depth, ref.depth, rtol=1e-6)  # the sample's depth_scale is 0.1 as well
    assert list(ds.objects) == [5]


def test_folder_errors_name_the_problem(tmp_path):
    root = make_folder(tmp_path, with_camera=False)
    with pytest.raises(InputError, match="camera.json"):
        FolderDataset(root).load_frame(0, 7)
    (root / "rgb" / "nonumber.png").write_bytes(b"")
    with pytest.raises(InputError, match="integer image id"):
        FolderDataset(root)
    with pytest.raises(InputError, match="neither a BOP dataset"):
        open_dataset(tmp_path)
