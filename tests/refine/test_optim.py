import pytest
import torch

from poserefine.refine import Lookahead, make_optimizer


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


@pytest.mark.parametrize("name", ["radam_lookahead", "radam", "adam"])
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
