"""Synthetic BOP data: files read back by BopDataset and PoseDataset, masks and depth against an independent Open3D
render of the written pose, occlusion, gt_info, determinism, resume, depth noise, lighting, the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from poserefine.io.bop import BopDataset
from poserefine.io.bop_files import gt_info
from poserefine.errors import InputError
from poserefine.geometry.pose import Pose
from poserefine.data.datasets import PoseDataset
from poserefine.synth.generate import (
    DEFAULT_K,
    DEPTH_NOISE_PRESETS,
    LIGHTING_PRESETS,
    SynthConfig,
    add_depth_noise,
    generate,
    models_from_paths,
    parse_preset,
    preset_text,
    render_scene,
    sample_light,
)
from tests.conftest import FOAM_BRICK, YCBV
from tests.render.conftest import reference_render

W, H = 160, 120
K_SMALL = np.diag([0.25, 0.25, 1.0]) @ DEFAULT_K
CFG = SynthConfig(width=W, height=H, K=tuple(K_SMALL.reshape(-1)), distance=(0.3, 0.5), images_per_scene=3)


@pytest.fixture(scope="module")
def brick_models():
    return models_from_paths([YCBV / "models"], only=[FOAM_BRICK])


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory, brick_models):
    root = tmp_path_factory.mktemp("synth")
    r = generate(brick_models, root, 4, CFG, progress=False)
    assert r["written"] == 4
    return root


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_bop_files_read_back_and_match_an_independent_render(synth_root):
    ds = BopDataset(synth_root, split="train_synth")
    assert ds.scene_ids() == [0, 1]  # 3 images per scene
    assert [(f.scene_id, f.im_id) for f in ds.frames()] == [(0, 0), (0, 1), (0, 2), (1, 0)]
    info = json.loads((synth_root / "models" / "models_info.json").read_text())
    src = json.loads((YCBV / "models" / "models_info.json").read_text())
    assert info["21"]["diameter"] == src["21"]["diameter"]
    assert (synth_root / "models" / "obj_000021.ply").read_bytes() == (YCBV / "models" / "obj_000021.ply").read_bytes()
    mesh = ds.mesh(FOAM_BRICK)
    checked = 0
    for ref in ds.frames():
        frame = ds.load_frame(ref.scene_id, ref.im_id)
        assert frame.rgb.shape == (H, W, 3) and np.allclose(frame.K, K_SMALL)
        (inst,) = ds.instances(ref.scene_id, ref.im_id)
        hit, z_ref = reference_render(mesh, inst.pose.R, inst.pose.t, frame.K, W, H)
        visib = ds.load_mask_visib(inst, (H, W))
        assert _iou(visib, hit) > 0.95
        both = visib & hit
        # depth: uint16 at 0.1 mm per unit; ray casting on the same mesh agrees to well under a millimetre
        assert np.abs(frame.depth[both] - z_ref[both]).max() < 5e-4
        assert (frame.depth[~hit] > 0).mean() > 0.5  # the background plane has depth too
        gi = json.loads((ds.scene_dir(ref.scene_id) / "scene_gt_info.json").read_text())[str(ref.im_id)][0]
        assert gi["px_count_visib"] == int(visib.sum()) and gi["visib_fract"] == 1.0
        checked += 1
    assert checked == 4
    pd = PoseDataset(synth_root, split="train_synth")
    assert len(pd) == 4 and pd[3]["obj_ids"].tolist() == [FOAM_BRICK] and pd[3]["image"].shape == (3, H, W)


def test_occlusion_visible_masks_and_gt_info(brick_models):
    mesh = brick_models[0].mesh
    R = np.eye(3)
    front, back = Pose(R, [0.0, 0.0, 0.35]), Pose(R, [0.03, 0.0, 0.5])
    bg = np.full((H, W, 3), 0.5, np.float32)
    s = render_scene([mesh, mesh], [back, front], K_SMALL, W, H, bg)
    assert s.masks[0].sum() > 300 and s.masks[1].sum() > 300
    assert not (s.masks_visib[0] & ~s.masks[0]).any() and not (s.masks_visib[1] & ~s.masks[1]).any()
    assert (s.masks_visib[1] == s.masks[1]).all()  # the front one is whole
    assert not (s.masks_visib[0] & s.masks_visib[1]).any()
    info = gt_info(s.masks[0], s.masks_visib[0], s.depth)
    assert 0.05 < info["visib_fract"] < 0.95
    assert info["px_count_all"] == s.masks[0].sum() and info["px_count_valid"] == info["px_count_all"] - 0
    # the composited depth is the nearer surface
    both = s.masks[0] & s.masks[1]
    assert both.any() and np.abs(s.depth[both] - 0.35).max() < 0.06
    # bop_toolkit's calc_2d_bbox: [x, y, x_max - x_min, y_max - y_min]
    ys, xs = np.nonzero(s.masks_visib[0])
    assert info["bbox_visib"] == [xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min()]
    # with several objects per image, generate writes visible masks inside the full ones
    cfg = SynthConfig(width=W, height=H, K=tuple(K_SMALL.reshape(-1)), distance=(0.3, 0.5), objects_per_image=(3, 3))
    from poserefine.synth.generate import _image_task

    scenes = [_image_task(i, brick_models, cfg, [], None) for i in range(4)]
    fr = [m_v.sum() / m.sum() for s in scenes for m, m_v in zip(s.masks, s.masks_visib) if m.sum()]
    assert len(fr) == 12 and min(fr) < 1.0


def test_same_seed_same_bytes_and_resume(tmp_path, brick_models, synth_root):
    a = tmp_path / "a"
    generate(brick_models, a, 2, CFG, progress=False)
    r = generate(brick_models, a, 4, CFG, progress=False)  # resume: only the two new images are rendered
    assert (r["written"], r["skipped"]) == (2, 2)
    files = sorted(p.relative_to(synth_root) for p in synth_root.rglob("*") if p.is_file())
    assert len(files) > 20
    for rel in files:
        assert (a / rel).read_bytes() == (synth_root / rel).read_bytes(), rel
    b = tmp_path / "b"
    generate(brick_models, b, 1, SynthConfig(**{**CFG.__dict__, "seed": 1}), progress=False)
    rgb = Path("train_synth/000000/rgb/000000.png")
    assert (b / rgb).read_bytes() != (synth_root / rgb).read_bytes()
    with pytest.raises(InputError, match="other arguments"):
        generate(brick_models, a, 4, SynthConfig(**{**CFG.__dict__, "seed": 1}), progress=False)


def test_worker_processes_write_the_same_bytes(tmp_path, brick_models, synth_root):
    r = generate(brick_models, tmp_path / "w", 4, CFG, workers=2, progress=False, flush_every=1)
    assert (r["written"], r["skipped"]) == (4, 0)
    files = sorted(p.relative_to(synth_root) for p in synth_root.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(tmp_path / "w") for p in (tmp_path / "w").rglob("*") if p.is_file())
    for rel in files:
        assert (tmp_path / "w" / rel).read_bytes() == (synth_root / rel).read_bytes(), rel


def test_depth_noise_model():
    rng = np.random.default_rng(0)
    depth = np.full((200, 200), 1.4, np.float32)
    depth[:, 100:] = 0.9  # a 0.5 m step: edge pixels on both sides
    cfg = DEPTH_NOISE_PRESETS["kinect"]
    out = add_depth_noise(depth, rng, cfg)
    far = out[:, :90][out[:, :90] > 0]
    assert far.std() == pytest.approx(cfg.sigma + cfg.quad * 1.0**2, rel=0.05)
    assert abs(far.mean() - 1.4) < 1e-3
    edge = out[:, 99:101]
    assert 0.4 < (edge == 0).mean() < 0.8  # edge_dropout 0.6 (+1% random dropout)
    assert (out[:, :90] == 0).mean() == pytest.approx(0.01, abs=0.005)
    assert add_depth_noise(depth, rng, DEPTH_NOISE_PRESETS["none"]) is depth


def test_a_config_reads_back_from_its_preset_text():
    """preset_text writes what parse_preset reads (--light and --depth-noise show their defaults with it)."""
    assert preset_text(LIGHTING_PRESETS["flat"], LIGHTING_PRESETS) == "flat"
    assert preset_text(DEPTH_NOISE_PRESETS["none"], DEPTH_NOISE_PRESETS) == "none"
    for text, presets in (("harsh,ambient=0.1:0.3,specular=0", LIGHTING_PRESETS),
                          ("kinect,dropout=0.05,sigma=0.0013", DEPTH_NOISE_PRESETS)):
        cfg = parse_preset(text, presets, "x")
        assert cfg not in presets.values() and parse_preset(preset_text(cfg, presets), presets, "x") == cfg


def test_lighting_presets_and_parsing(brick_models):
    cfg = parse_preset("harsh,ambient=0.1:0.3,specular=0", LIGHTING_PRESETS, "--light")
    assert cfg.ambient == (0.1, 0.3) and cfg.specular == (0.0, 0.0) and cfg.angle_deg == LIGHTING_PRESETS["harsh"].angle_deg
    assert parse_preset("dropout=0.2", DEPTH_NOISE_PRESETS, "--depth-noise").dropout == 0.2
    with pytest.raises(InputError, match="unknown preset"):
        parse_preset("sunny", LIGHTING_PRESETS, "--light")
    with pytest.raises(InputError, match="unknown key"):
        parse_preset("harsh,gloss=1", LIGHTING_PRESETS, "--light")
    mesh = brick_models[0].mesh
    from poserefine.render import render_mesh

    pose = Pose(np.eye(3), [0.0, 0.0, 0.35])
    bg = np.zeros((H, W, 3), np.float32)
    flat = render_scene([mesh], [pose], K_SMALL, W, H, bg, sample_light(np.random.default_rng(0), LIGHTING_PRESETS["flat"]))
    plain = render_mesh(mesh, pose.R, pose.t, K_SMALL, W, H).rgb[0].permute(1, 2, 0).numpy()
    m = flat.masks[0]
    assert np.abs(flat.rgb[m] - plain[m]).max() < 1e-5  # flat = the renderer's albedo
    means = []
    for seed in range(3):
        s = render_scene([mesh], [pose], K_SMALL, W, H, bg, sample_light(np.random.default_rng(seed), LIGHTING_PRESETS["harsh"]))
        means.append(float(s.rgb[m].mean() / plain[m].mean()))
    assert max(abs(v - 1) for v in means) > 0.2  # harsh light changes the brightness a lot


def test_cli_writes_a_dataset_and_reports_bad_input(tmp_path):
    from cli.main import cli

    out = tmp_path / "ds"
    K = ",".join(str(v) for v in (K_SMALL[0, 0], K_SMALL[1, 1], K_SMALL[0, 2], K_SMALL[1, 2]))
    info = tmp_path / "info.json"
    sym = {"21": {"diameter": 102.964095, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}}
    info.write_text(json.dumps(sym))
    args = ["synth", "--models", str(YCBV / "models_textured" / "obj_000021.obj"), "--model-units", "mm",
            "--models-info", str(info), "--out", str(out), "--n-images", "2", "--width", str(W), "--height", str(H),
            "--K", K, "--distance", "0.3,0.5", "--light", "harsh", "--depth-noise", "kinect", "--augment"]
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 0, res.output
    assert "wrote 2 images" in res.output
    ds = BopDataset(out, split="train_synth")
    assert ds.is_symmetric(21)  # symmetries kept from --models-info
    assert ds.mesh(21).vertices.shape[0] > 1000
    assert len(PoseDataset(out)) == 2
    bad = CliRunner().invoke(cli, args[:-5] + ["--light", "sunny"])
    assert bad.exit_code == 2 and "unknown preset" in bad.output
