"""Stage-1 network pieces: reference values, gradients, round trips, and a tiny network that overfits."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from poserefine.io.weights import WeightsMissingWarning
from poserefine.model.backbone import ResNet, build_resnet, load_pretrained
from poserefine.model.checkpoint import ObjectSet, load_model, save_checkpoint
from poserefine.model.fcos import batched_nms, box_iou, fcos_targets, giou_loss, locations, nms, sigmoid_focal_loss
from poserefine.model.loss import Stage1Loss, point_matching_loss, symmetry_transforms
from poserefine.model.network import NetworkConfig, Self6DNet
from poserefine.model.posecoding import (
    allocentric_to_egocentric, decode_translation, egocentric_to_allocentric, encode_translation, ray_rotation,
)
from poserefine.model.roi import paste_masks, roi_align, square_rois
from poserefine.geometry import rotvec_to_matrix

TINY = dict(obj_ids=[1], diameters=[0.104], backbone=18, base_width=8, fpn_channels=16, fused_channels=8, num_levels=3,
            head_convs=1, roi_size=8, branch_channels=16, pretrained=False, fcos_sizes=(32.0, 64.0))


def tiny_net(**kw) -> Self6DNet:
    torch.manual_seed(0)
    return Self6DNet(NetworkConfig(**{**TINY, **kw}))


# -- backbone ------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("depth,count", [(18, 11_176_512), (34, 21_284_672), (50, 23_508_032)])
def test_resnet_parameter_count_matches_torchvision(depth, count):
    # torchvision's resnet18/34/50 have 11,689,512 / 21,797,672 / 25,557,032 parameters; minus the fc layer
    net = ResNet(depth, freeze_stages=0)
    assert sum(p.numel() for p in net.parameters()) == count
    keys = set(net.state_dict())
    assert {"conv1.weight", "bn1.running_var", "layer1.0.conv1.weight", "layer2.0.downsample.0.weight",
            "layer2.0.downsample.1.running_mean", "layer4.1.bn2.weight"} <= keys


def test_backbone_freezes_first_three_stages_and_their_batchnorm():
    net = ResNet(18, base_width=8, freeze_stages=3).train()
    frozen = [n for n, p in net.named_parameters() if not p.requires_grad]
    assert all(n.startswith(("conv1", "bn1", "layer1", "layer2")) for n in frozen)
    assert any(n.startswith("layer2") for n in frozen) and all(p.requires_grad for n, p in net.named_parameters() if n.startswith("layer3"))
    assert not net.layer2[0].bn1.training and net.layer3[0].bn1.training
    c3, c4, c5 = net(torch.rand(1, 3, 64, 96))
    assert c3.shape[-2:] == (8, 12) and c4.shape[-2:] == (4, 6) and c5.shape[-2:] == (2, 3)


def test_pretrained_weights_load_from_a_file_or_warn(tmp_path, monkeypatch):
    monkeypatch.delenv("POSEREFINE_RESNET_WEIGHTS", raising=False)
    src = ResNet(18, freeze_stages=0)
    state = dict(src.state_dict(), **{"fc.weight": torch.zeros(1000, 512), "fc.bias": torch.zeros(1000)})
    torch.save(state, tmp_path / "r18.pth")
    net, loaded = build_resnet(18, pretrained=str(tmp_path / "r18.pth"))
    assert loaded and torch.equal(net.layer3[1].conv2.weight, src.layer3[1].conv2.weight)
    with pytest.warns(WeightsMissingWarning, match="randomly initialised"):
        assert not load_pretrained(ResNet(18), allow_download=False)


# -- FCOS pieces -----------------------------------------------------------------------------------------------------
def test_focal_loss_reference_values():
    logits = torch.tensor([0.5, -1.0])
    targets = torch.tensor([1.0, 0.0])
    p = 1 / (1 + math.exp(-0.5))
    q = 1 / (1 + math.exp(1.0))  # p of the negative; p_t = 1 - q
    want = [0.25 * (1 - p) ** 2 * -math.log(p), 0.75 * q ** 2 * -math.log(1 - q)]
    assert torch.allclose(sigmoid_focal_loss(logits, targets), torch.tensor(want), atol=1e-7)
    x = torch.randn(6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda z: sigmoid_focal_loss(z, torch.tensor([1.0, 0, 1, 0, 0, 1], dtype=torch.float64)), (x,))


def test_giou_reference_values_and_gradient():
    a = torch.tensor([[0.0, 0, 2, 2], [0, 0, 1, 1], [0, 0, 2, 2]])
    b = torch.tensor([[1.0, 1, 3, 3], [2, 0, 3, 1], [0, 0, 2, 2]])
    # overlap: IoU 1/7, enclosing 9, union 7; disjoint: IoU 0, enclosing 3, union 2; identical: 0
    want = torch.tensor([1 - (1 / 7 - 2 / 9), 1 + 1 / 3, 0.0])
    assert torch.allclose(giou_loss(a, b), want, atol=1e-6)
    p = torch.tensor([[0.2, 0.1, 2.3, 1.9]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: giou_loss(x, b[:1].double()), (p,))


def test_nms_keeps_the_best_of_each_overlapping_group():
    boxes = torch.tensor([[0.0, 0, 10, 10], [1, 1, 11, 11], [20, 20, 30, 30], [0, 0, 10, 9], [21, 21, 30, 30]])
    scores = torch.tensor([0.9, 0.8, 0.7, 0.95, 0.3])
    # IoU(0,1) = 81/119 = 0.68, IoU(0,3) = 0.9, IoU(2,4) = 0.81, IoU(1,3) = 72/118 = 0.61
    assert box_iou(boxes[:1], boxes[1:2]).item() == pytest.approx(81 / 119)
    assert nms(boxes, scores, 0.5).tolist() == [3, 2]
    assert nms(boxes, scores, 0.65).tolist() == [3, 1, 2]
    assert nms(boxes, scores, 0.95).tolist() == [3, 0, 1, 2, 4]
    assert sorted(batched_nms(boxes, scores, torch.tensor([0, 1, 0, 0, 1]), 0.5).tolist()) == [1, 2, 3, 4]


def test_fcos_targets_assign_inside_centre_and_smallest_box():
    pts = locations([(4, 4)], (8,))
    boxes = torch.tensor([[0.0, 0, 32, 32], [8, 8, 24, 24]])
    cls, reg = fcos_targets(pts, (8,), boxes, torch.tensor([0, 1]), sizes=(), center_radius=1.5)
    grid = cls.view(4, 4)
    # the 4 centre cells (centres 12 and 20) lie in both boxes: the smaller (label 1) wins; the ring of the big box
    # is outside its centre radius (|dx| < 12) only at the corners cells 4 and 28... all within 12 of 16 -> label 0
    assert (grid[1:3, 1:3] == 1).all() and grid[0, 0] == -1
    assert reg.view(4, 4, 4)[1, 1].tolist() == [4.0, 4.0, 12.0, 12.0]


# -- ROI-Align -------------------------------------------------------------------------------------------------------
def test_roi_align_matches_hand_computed_bilinear_values():
    f = torch.tensor([[[[1.0, 2.0], [3.0, 4.0]]]])
    # one sample at corner-convention point (0.75, 1.25) = index coordinates (0.25, 0.75):
    # top row 1 + 0.25 = 1.25, bottom row 3.25, mixed 0.25/0.75 -> 2.75
    box = torch.tensor([[0.5, 1.0, 1.0, 1.5]])
    assert roi_align(f, box, torch.tensor([0]), 1, 1.0, 1).item() == pytest.approx(2.75)
    # spatial_scale: the same point in image pixels at stride 4
    assert roi_align(f, box * 4, torch.tensor([0]), 1, 0.25, 1).item() == pytest.approx(2.75)
    # 2x2 bins, 2x2 samples each, on a map linear in (x, y): exact bin-centre values
    yy, xx = torch.meshgrid(torch.arange(8.0), torch.arange(8.0), indexing="ij")
    lin = (2 * (xx + 0.5) + 3 * (yy + 0.5))[None, None]
    out = roi_align(lin.expand(2, 1, 8, 8).contiguous(), torch.tensor([[2.0, 1.0, 6.0, 5.0]]), torch.tensor([1]), 2, 1.0, 2)
    want = torch.tensor([[2 * 3 + 3 * 2, 2 * 5 + 3 * 2], [2 * 3 + 3 * 4, 2 * 5 + 3 * 4]], dtype=torch.float32)
    assert torch.allclose(out[0, 0], want, atol=1e-5)


def test_roi_align_gradients():
    f = torch.rand(2, 2, 6, 7, dtype=torch.float64, requires_grad=True)
    boxes = torch.tensor([[1.3, 0.7, 4.9, 5.1], [0.2, 1.1, 3.3, 2.5], [2.0, 2.0, 6.0, 5.5]], dtype=torch.float64, requires_grad=True)
    idx = torch.tensor([0, 1, 0])
    assert torch.autograd.gradcheck(lambda a, b: roi_align(a, b, idx, 3, 1.0, 2), (f, boxes), atol=1e-5)


def test_paste_masks_inverts_roi_align_on_a_smooth_mask():
    H, W = 40, 50
    yy, xx = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    full = torch.exp(-((xx - 22) ** 2 + (yy - 18) ** 2) / 80.0)
    rois = square_rois(torch.tensor([[10.0, 8.0, 34.0, 28.0]]), 1.2)
    assert torch.allclose(rois[0], torch.tensor([7.6, 3.6, 36.4, 32.4]))
    crop = roi_align(full[None, None], rois, torch.tensor([0]), 28, 1.0, 2)[:, 0]
    back = paste_masks(crop, rois, H, W)[0]
    inside = (xx > 9) & (xx < 35) & (yy > 5) & (yy < 31)
    assert (back - full)[inside].abs().max() < 0.02


# -- pose parametrisation --------------------------------------------------------------------------------------------
def test_ray_rotation_reference_and_allocentric_round_trip():
    th = 0.3
    ray = torch.tensor([[math.sin(th), 0.0, math.cos(th)]], dtype=torch.float64)
    Ry = torch.tensor([[math.cos(th), 0, math.sin(th)], [0, 1, 0], [-math.sin(th), 0, math.cos(th)]], dtype=torch.float64)
    assert torch.allclose(ray_rotation(ray)[0], Ry, atol=1e-12)
    assert torch.allclose(ray_rotation(torch.tensor([[0.0, 0, 1]]))[0], torch.eye(3))
    g = torch.Generator().manual_seed(0)
    rays = torch.randn(5, 3, generator=g, dtype=torch.float64)
    rays[:, 2] = rays[:, 2].abs() + 0.5
    rays = rays / rays.norm(dim=1, keepdim=True)
    Rr = ray_rotation(rays)
    assert torch.allclose(Rr @ torch.tensor([0, 0, 1.0], dtype=torch.float64), rays, atol=1e-12)
    assert torch.allclose(Rr.transpose(1, 2) @ Rr, torch.eye(3, dtype=torch.float64).expand(5, 3, 3), atol=1e-12)
    R = rotvec_to_matrix(torch.randn(5, 3, generator=g, dtype=torch.float64))
    assert torch.allclose(allocentric_to_egocentric(egocentric_to_allocentric(R, rays), rays), R, atol=1e-12)
    # same allocentric rotation, object moved sideways: it turns with the ray, its view from the camera unchanged
    R_e = allocentric_to_egocentric(torch.eye(3, dtype=torch.float64)[None], ray)[0]
    assert torch.allclose(R_e, Ry)


def test_translation_decode_encode_round_trip():
    K = torch.tensor([[[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0, 0, 1]]]).expand(3, 3, 3)
    t = torch.tensor([[0.05, -0.03, 0.6], [-0.1, 0.08, 0.9], [0.0, 0.0, 1.2]])
    rois = torch.tensor([[250.0, 200, 330, 280], [100, 300, 190, 390], [300, 220, 340, 260]])
    d = torch.tensor([0.1, 0.2, 0.15])
    off, lz = encode_translation(t, rois, K, d)
    t2, c = decode_translation(off, lz, rois, K, d)
    assert torch.allclose(t2, t, atol=1e-6)
    p = (K @ t[..., None])[..., 0]
    assert torch.allclose(c, p[:, :2] / p[:, 2:], atol=1e-3)
    # zero outputs: ROI centre, diameter filling the window
    t0, _ = decode_translation(torch.zeros(1, 2), torch.zeros(1), rois[2:], K[:1], d[2:])
    assert t0[0, 2].item() == pytest.approx(math.sqrt(572.4 * 573.6) / 40 * 0.15, rel=1e-6)


# -- losses ----------------------------------------------------------------------------------------------------------
def test_point_matching_loss_values_and_symmetry():
    pts = torch.tensor([[[0.01, 0.02, 0.0], [-0.03, 0.0, 0.01], [0.0, -0.02, -0.02]]])
    I = torch.eye(3)[None]
    off = torch.tensor([[0.004, -0.002, 0.001]])
    assert point_matching_loss(I, off, I, torch.zeros(1, 3), pts).item() == pytest.approx(0.007)
    Rz = torch.tensor([[[-1.0, 0, 0], [0, -1, 0], [0, 0, 1]]])
    no_sym = point_matching_loss(Rz, torch.zeros(1, 3), I, torch.zeros(1, 3), pts).item()
    assert no_sym == pytest.approx((0.06 + 0.06 + 0.04) / 3)
    T = np.eye(4)
    T[:3, :3] = Rz[0].numpy()
    sym = torch.tensor(symmetry_transforms([T]), dtype=torch.float32)[None]
    assert point_matching_loss(Rz, torch.zeros(1, 3), I, torch.zeros(1, 3), pts, sym).item() == pytest.approx(0.0, abs=1e-8)
    cont = symmetry_transforms((), [{"axis": np.array([0, 0, 1.0]), "offset": np.zeros(3)}], continuous_steps=4)
    assert cont.shape == (4, 4, 4) and np.allclose(cont[2, :3, :3], Rz[0].numpy(), atol=1e-12)


def test_continuous_symmetry_turns_about_the_axis_through_its_offset():
    off = np.array([0.01, -0.02, 0.03])
    quarter = symmetry_transforms((), [{"axis": np.array([2.0, 0, 0]), "offset": off}], continuous_steps=4)[1]
    move = lambda p: quarter[:3, :3] @ p + quarter[:3, 3]  # noqa: E731
    # a quarter turn about +x (right-handed: y -> z) around the offset; points on the axis line stay
    assert np.allclose(move(off + [0, 0.05, 0]), off + [0, 0, 0.05], atol=1e-12)
    assert np.allclose(move(off + [0.07, 0, 0]), off + [0.07, 0, 0], atol=1e-12)


# -- the network -----------------------------------------------------------------------------------------------------


def _batch(n=2, seed=0):
    from tests.toy import ToyPoseDataset
    from poserefine.data.loading import collate_pose_batch

    ds = ToyPoseDataset(n, size=(128, 96), seed=seed)
    return ds, collate_pose_batch([ds[i] for i in range(n)])


def test_network_outputs_differentiable_poses_for_given_rois():
    net = tiny_net().train()
    ds, b = _batch(2)
    out = net(b["image"], b["K"], rois=b["boxes"], labels=[torch.zeros(1, dtype=torch.long)] * 2)
    R, t, m = out["R"], out["t"], out["mask_logits"]
    assert R.shape == (2, 3, 3) and t.shape == (2, 3) and m.shape == (2, 8, 8)
    assert torch.allclose(R.transpose(1, 2) @ R, torch.eye(3).expand(2, 3, 3), atol=1e-5)
    assert (t[:, 2] > 0).all()
    (R.sum() + t.sum() + m.sum()).backward()
    br = net.branches
    assert br.rot_fc.weight.grad.abs().sum() > 0 and br.z_fc.weight.grad.abs().sum() > 0 and br.mask_out.weight.grad.abs().sum() > 0
    assert net.backbone.layer4[0].conv1.weight.grad.abs().sum() > 0
    assert net.backbone.layer1[0].conv1.weight.grad is None
    det = net.eval()(b["image"], b["K"])
    assert det["boxes"].shape[1] == 4 and len(det["R"]) == len(det["scores"])


def test_checkpoint_round_trip(tmp_path):
    net = tiny_net().eval()
    objs = ObjectSet([1], [0.104], np.random.default_rng(0).normal(size=(1, 50, 3)).astype(np.float32) * 0.03,
                     [np.eye(4, dtype=np.float32)[None]], [False])
    save_checkpoint(tmp_path / "m.pt", net, objs, {"epoch": 3})
    net2 = load_model(tmp_path / "m.pt")
    assert net2.config == net.config and net2.objects.obj_ids == [1] and np.array_equal(net2.objects.points, objs.points)
    _, b = _batch(1)
    rois, labels = b["boxes"], [torch.zeros(1, dtype=torch.long)]
    with torch.no_grad():
        o1, o2 = net(b["image"], b["K"], rois, labels), net2(b["image"], b["K"], rois, labels)
    assert torch.equal(o1["R"], o2["R"]) and torch.equal(o1["mask_logits"], o2["mask_logits"])


def test_tiny_network_overfits_one_batch():
    from poserefine.refine.optim import make_optimizer

    net = tiny_net(branch_channels=16).train()
    ds, b = _batch(2)
    pts = torch.tensor(ds.mesh.sample_points(100))
    crit = Stage1Loss([pts], [torch.eye(4)[None]], sizes=net.config.fcos_sizes)
    opt = make_optimizer([{"params": [p for p in net.parameters() if p.requires_grad], "lr": 3e-4}], "adam")
    labels = [torch.zeros(1, dtype=torch.long)] * 2
    gt = {"boxes": b["boxes"], "labels": labels, "masks": b["masks"], "R": torch.cat(b["R"]), "t": torch.cat(b["t"])}
    losses = []
    for _ in range(40):
        out = net(b["image"], b["K"], rois=b["boxes"], labels=labels)
        terms = crit(out, gt, net.strides)
        opt.zero_grad()
        terms["total"].backward()
        opt.step()
        losses.append({k: float(v.detach()) for k, v in terms.items()})
    assert losses[-1]["total"] < 0.5 * losses[0]["total"], (losses[0], losses[-1])
    assert losses[-1]["pose"] < 0.5 * losses[0]["pose"]
