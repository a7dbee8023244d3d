import pytest
import torch

from poserefine.refine import Lookahead, make_optimizer
from poserefine.refine.optim import OPTIMIZERS


def test_lookahead_syncs_every_k_steps_halfway():
    p = torch.nn.Parameter(torch.zeros(1))
    inner = torch.optim.SGD([p], lr=1.0)
    opt = Lookahead(inner, k=2, alpha=0.5)
    for _ in range(2):
        opt.zero_grad()
        p.grad = torch.ones(1) * -1.0  # SGD moves +1 per step
        opt.step()
    # fast weights reached 2, slow weights move halfway from 0: 1, and the fast weights restart there
    assert p.item() == pytest.approx(1.0)
    opt.zero_grad()
    p.grad = torch.ones(1) * -1.0
    opt.step()
    assert p.item() == pytest.approx(2.0)


@pytest.mark.parametrize("name", list(OPTIMIZERS))
def test_optimizers_minimise_a_quadratic(name):
    x = torch.tensor([1.0, -2.0], requires_grad=True)
    opt = make_optimizer([{"params": [x], "lr": 0.05}], name)
    for _ in range(1000):  # Lookahead halves the progress of each 6-step window
        opt.zero_grad()
        (x**2).sum().backward()
        opt.step()
    assert x.abs().max().item() < 0.05


def test_unknown_optimizer():
    with pytest.raises(ValueError, match="unknown optimizer"):
        make_optimizer([{"params": [torch.zeros(1, requires_grad=True)], "lr": 0.1}], "sgd9")


def test_lookahead_state_round_trip_keeps_lr_changes_reaching_the_inner_optimiser():
    import torch

    from poserefine.refine.optim import make_optimizer

    p = torch.nn.Parameter(torch.ones(3))
    opt = make_optimizer([{"params": [p], "lr": 0.1}])
    for _ in range(7):
        opt.zero_grad()
        (p ** 2).sum().backward()
        opt.step()
    q = torch.nn.Parameter(p.detach().clone())
    opt2 = make_optimizer([{"params": [q], "lr": 0.1}])
    import io

    buf = io.BytesIO()
    torch.save(opt.state_dict(), buf)  # as a checkpoint on disk: no tensor shared with the running optimiser
    buf.seek(0)
    opt2.load_state_dict(torch.load(buf))
    for g in opt2.param_groups:
        g["lr"] = 0.01
    assert opt2.inner.param_groups[0]["lr"] == 0.01
    for o, x in ((opt, p), (opt2, q)):
        for g in o.param_groups:
            g["lr"] = 0.01
        o.zero_grad()
        (x ** 2).sum().backward()
        o.step()
    torch.testing.assert_close(p, q)  # the restored optimiser continues exactly as the original


@pytest.mark.parametrize("name", ["adam", "radam_lookahead"])
def test_scale_last_step_scales_each_row_and_keeps_lookahead_consistent(name):
    from poserefine.refine.optim import Lookahead, scale_last_step

    p = torch.zeros(3, 2, requires_grad=True)
    opt = make_optimizer([{"params": [p], "lr": 0.1}], name)
    free = torch.zeros(3, 2, requires_grad=True)
    free_opt = make_optimizer([{"params": [free], "lr": 0.1}], name)
    for step in range(12):
        before, free_before = p.detach().clone(), free.detach().clone()
        for q, o in ((p, opt), (free, free_opt)):
            o.zero_grad()
            ((q - torch.tensor([1.0, -2.0])) ** 2).sum().backward()
            o.step()
        scale_last_step(opt, p, before, torch.tensor([1.0, 0.5, 0.0]))
        if step == 0:  # the same optimiser state so far: the first steps compare exactly
            full = free.detach() - free_before
            assert torch.allclose(p.detach() - before, full * torch.tensor([1.0, 0.5, 0.0])[:, None])
        if isinstance(opt, Lookahead) and opt.synchronised:
            assert torch.equal(opt.slow_weights(p), p.detach())  # the next sync starts from the scaled position
    assert torch.equal(p.detach()[2], torch.zeros(2))  # scale 0 never moves
    assert torch.allclose(p.detach()[0], free.detach()[0])  # scale 1 is the optimiser's own step


def test_pose_adam_takes_torch_adams_steps_bit_for_bit():
    from poserefine.refine.optim import PoseAdam

    gen = torch.Generator().manual_seed(0)
    ours = [torch.randn(4, 3, generator=gen).requires_grad_(), torch.randn(4, 3, generator=gen).requires_grad_()]
    theirs = [p.detach().clone().requires_grad_() for p in ours]
    groups = lambda ps: [{"params": [ps[0]], "lr": 0.03}, {"params": [ps[1]], "lr": 0.002}]  # noqa: E731
    a, b = PoseAdam(groups(ours)), torch.optim.Adam(groups(theirs))
    for step in range(60):
        grads = [torch.randn(4, 3, generator=gen) * 10.0 ** (step % 5 - 2) for _ in ours]
        for opt, params in ((a, ours), (b, theirs)):
            opt.zero_grad()
            for p, g in zip(params, grads):
                p.grad = g.clone()
            opt.step()
        assert all(torch.equal(p, q) for p, q in zip(ours, theirs)), step
    a.zero_grad()
    assert all(p.grad is None for p in ours)


def test_the_refine_path_does_not_import_torch_dynamo():
    """torch.optim's first optimiser imports torch._dynamo (1.4 s); the default refinement uses none."""
    import subprocess
    import sys

    code = ("import sys, warnings; warnings.simplefilter('ignore')\n"
            "from poserefine import BopDataset, LossWeights, RefineConfig, Refiner\n"
            "from tests.conftest import YCBV\n"
            "ds = BopDataset(YCBV, symmetric_obj_ids=(14, 21)); inst = ds.instances(1, 1)[2]\n"
            "Refiner(RefineConfig(iters=3, weights=LossWeights(perceptual=0.0))).refine(\n"
            "    ds.load_frame(1, 1), ds.mesh(inst.obj_id), inst.pose, ds.load_mask_visib(inst))\n"
            "print('torch._dynamo' in sys.modules)\n")
    from tests.conftest import REPO

    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "False"


def test_the_settings_name_every_optimizer_there_is():
    """RefineConfig's choices (torch-free, for the CLI) are the optimisers :data:`OPTIMIZERS` builds."""
    from poserefine.refine.config import OPTIMIZER_NAMES
    from poserefine.refine.optim import OPTIMIZERS

    assert OPTIMIZER_NAMES == tuple(OPTIMIZERS)
