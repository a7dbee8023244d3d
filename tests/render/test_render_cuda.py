"""The CUDA path (torch rasterizer, no Open3D) gives the CPU result; skipped without a GPU."""

from __future__ import annotations

import pytest
import torch

from poserefine.render import Renderer, render_mesh

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA is not available")


def test_cuda_render_matches_cpu(brick_textured, brick_gt_pose, camera_K):
    R, t = (torch.tensor(x, dtype=torch.float32) for x in brick_gt_pose)
    cpu = render_mesh(brick_textured, R, t, camera_K, 640, 480, crop=(300, 130, 200, 200), size=128)
    gpu = render_mesh(brick_textured, R, t, camera_K, 640, 480, crop=(300, 130, 200, 200), size=128, device="cuda")
    assert gpu.rgb.is_cuda and gpu.face_index.is_cuda
    union = cpu.hard_mask | gpu.hard_mask.cpu()
    assert union.sum() > 3000
    assert ((cpu.face_index == gpu.face_index.cpu()) & union).sum() / union.sum() > 0.995
    both = cpu.hard_mask & gpu.hard_mask.cpu()
    assert (cpu.depth - gpu.depth.cpu())[both].abs().max() < 1e-5
    assert (cpu.soft_mask - gpu.soft_mask.cpu()).abs().mean() < 1e-3


def test_cuda_gradients_match_cpu(brick, brick_gt_pose, camera_K):
    R, t0 = (torch.tensor(x, dtype=torch.float32) for x in brick_gt_pose)
    grads = []
    for module in (Renderer(brick), Renderer(brick).to("cuda")):
        dev = module.vertices.device
        t = t0.to(dev).clone().requires_grad_(True)
        out = module(R.to(dev), t, torch.tensor(camera_K, device=dev), 640, 480, crop=(300, 130, 200, 200), size=96)
        (out.rgb.sum() + out.depth.sum() + out.soft_mask.sum()).backward()
        grads.append(t.grad.cpu())
    assert torch.isfinite(grads[1]).all()
    assert torch.allclose(grads[0], grads[1], rtol=5e-3, atol=1e-3 * float(grads[0].abs().max()))
