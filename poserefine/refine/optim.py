"""Optimisers for pose refinement: Adam or RAdam, either inside Lookahead (RAdam + Lookahead, a.k.a. "Ranger", is the
paper's choice), and the per-hypothesis scaling of a step."""

from __future__ import annotations

from typing import Callable, Iterable

import torch

__all__ = ["Lookahead", "OPTIMIZERS", "PoseAdam", "make_optimizer", "make_pose_optimizer", "scale_last_step",
           "backward_capped", "scaled_step"]


class Lookahead(torch.optim.Optimizer):
    """Lookahead (Zhang et al. 2019): every ``k`` inner steps, move slow weights ``alpha`` of the way to the fast
    weights and restart the fast weights from there.

    Args:
        inner: the fast optimiser.
        k: synchronisation period.
        alpha: slow-weight step.
    """

    def __init__(self, inner: torch.optim.Optimizer, k: int = 6, alpha: float = 0.5):
        if k < 1 or not 0.0 < alpha <= 1.0:
            raise ValueError(f"Lookahead needs k >= 1 and 0 < alpha <= 1, got k={k}, alpha={alpha}")
        self.inner, self.k, self.alpha = inner, k, alpha
        self.param_groups = inner.param_groups
        self.defaults = inner.defaults
        self.state = inner.state
        self._steps = 0
        self.synchronised = False  # whether the last step moved the fast weights to the slow ones
        self._slow = [[p.detach().clone() for p in g["params"]] for g in self.param_groups]

    def zero_grad(self, set_to_none: bool = True) -> None:
        self.inner.zero_grad(set_to_none=set_to_none)

    @torch.no_grad()
    def step(self, closure=None):
        loss = self.inner.step(closure)
        self._steps += 1
        self.synchronised = self._steps % self.k == 0
        if self.synchronised:
            for group, slows in zip(self.param_groups, self._slow):
                for p, slow in zip(group["params"], slows):
                    slow.add_(p - slow, alpha=self.alpha)
                    p.copy_(slow)
        return loss

    def slow_weights(self, param: torch.Tensor) -> torch.Tensor:
        """The slow weights of one of the optimised parameters."""
        for group, slows in zip(self.param_groups, self._slow):
            for p, slow in zip(group["params"], slows):
                if p is param:
                    return slow
        raise KeyError("not a parameter of this optimiser")

    def state_dict(self):
        return {"inner": self.inner.state_dict(), "slow": self._slow, "steps": self._steps}

    def load_state_dict(self, state) -> None:
        self.inner.load_state_dict(state["inner"])
        # torch rebinds the inner optimiser's param_groups and state: share the new ones, or lr changes made through
        # this wrapper would no longer reach the inner optimiser
        self.param_groups, self.state = self.inner.param_groups, self.inner.state
        self._slow = [[s.to(p.device, p.dtype).clone() for s, p in zip(slows, g["params"])]
                      for slows, g in zip(state["slow"], self.param_groups)]
        self._steps = state["steps"]


class PoseAdam:
    """Adam as ``torch.optim.Adam`` computes it on the CPU (its single-tensor path: the same operations in the same
    order, so the same bits; tested), for the refiner's few pose parameters, without ``torch.optim``: the first
    ``torch.optim.Optimizer`` a process builds imports ``torch._dynamo``, seconds on a CPU, which every
    ``poserefine refine`` call paid.

    Args:
        param_groups: dicts with ``params`` and their ``lr``.
        betas, eps: as torch's Adam (its defaults); no weight decay, no AMSGrad.
    """

    def __init__(self, param_groups: Iterable[dict], betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        self.param_groups = [dict(group, params=list(group["params"])) for group in param_groups]
        self.betas, self.eps = betas, eps
        self.state: dict[torch.Tensor, dict] = {}

    def zero_grad(self, set_to_none: bool = True) -> None:
        for group in self.param_groups:
            for p in group["params"]:
                if set_to_none:
                    p.grad = None
                elif p.grad is not None:
                    p.grad.zero_()

    @torch.no_grad()
    def step(self) -> None:
        beta1, beta2 = self.betas
        for group in self.param_groups:
            for p in group["params"]:
                if p.grad is None:
                    continue
                state = self.state.get(p)
                if state is None:
                    zeros = dict(memory_format=torch.preserve_format)
                    state = self.state[p] = {"step": 0.0, "exp_avg": torch.zeros_like(p, **zeros),
                                             "exp_avg_sq": torch.zeros_like(p, **zeros)}
                state["step"] += 1.0
                exp_avg, exp_avg_sq, grad = state["exp_avg"], state["exp_avg_sq"], p.grad
                exp_avg.lerp_(grad, 1 - beta1)
                exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
                step_size = group["lr"] / (1 - beta1 ** state["step"])
                denom = (exp_avg_sq.sqrt() / (1 - beta2 ** state["step"]) ** 0.5).add_(self.eps)
                p.addcdiv_(exp_avg, denom, value=-step_size)


# name -> the optimiser over the parameter groups (each group carries its own ``lr``)
OPTIMIZERS: dict[str, Callable[[list[dict]], torch.optim.Optimizer]] = {
    "adam": lambda groups: torch.optim.Adam(groups),
    "adam_lookahead": lambda groups: Lookahead(torch.optim.Adam(groups)),
    "radam_lookahead": lambda groups: Lookahead(torch.optim.RAdam(groups)),  # as in Self6D
    "radam": lambda groups: torch.optim.RAdam(groups),
}


def make_optimizer(param_groups: Iterable[dict], name: str = "radam_lookahead") -> torch.optim.Optimizer:
    """The optimiser :data:`OPTIMIZERS` names; ``param_groups`` carry their own ``lr``."""
    if name not in OPTIMIZERS:
        raise ValueError(f"unknown optimizer {name!r}; use {', '.join(OPTIMIZERS)}")
    return OPTIMIZERS[name](list(param_groups))


def make_pose_optimizer(param_groups: Iterable[dict], name: str) -> torch.optim.Optimizer | PoseAdam:
    """The refiner's optimiser: :class:`PoseAdam` for ``"adam"`` (the same steps as torch's, without importing
    ``torch._dynamo``), else :func:`make_optimizer`'s."""
    if name == "adam":
        return PoseAdam(param_groups)
    return make_optimizer(param_groups, name)


@torch.no_grad()
def scale_last_step(opt: torch.optim.Optimizer | PoseAdam, param: torch.Tensor, before: torch.Tensor, scale: torch.Tensor) -> None:
    """Scale the step ``opt`` just took on each row of ``param``: ``param = before + scale * (param - before)``.

    A per-row step size on top of the optimiser's (row k: hypothesis k of a batched refinement); ``scale`` 0 keeps a
    row where it was, 1 leaves the step as it is. When a :class:`Lookahead` step has just synchronised, its slow
    weights follow, so the next synchronisation starts from the scaled position.

    Args:
        param: ``(B, ...)`` the optimised parameter after ``opt.step()``.
        before: ``(B, ...)`` its value before the step.
        scale: ``(B,)`` factors.
    """
    shape = (-1,) + (1,) * (param.dim() - 1)
    param.copy_(before + scale.to(param.dtype).reshape(shape) * (param - before))
    if isinstance(opt, Lookahead) and opt.synchronised:
        opt.slow_weights(param).copy_(param)


def backward_capped(opt: torch.optim.Optimizer | PoseAdam, params: tuple[torch.Tensor, ...], loss: torch.Tensor,
                    keep: torch.Tensor, max_norm: float) -> tuple[list[bool], list[torch.Tensor]]:
    """Backward the rows of ``loss`` ``(B,)`` that ``keep`` ``(B,)`` (bool) marks, into ``params`` (each ``(B, D)``),
    and cap each row's gradient norm at ``max_norm``; non-finite gradients become 0. Returns, per row, whether all
    its gradients were finite (a row that is not is diverging), and the gradients before the cap (a second-order
    step needs their size)."""
    opt.zero_grad()
    torch.where(torch.isfinite(loss), loss, torch.zeros_like(loss)).mul(keep.to(loss.dtype)).sum().backward()
    with torch.no_grad():
        finite = torch.stack([torch.isfinite(p.grad).all(dim=1) for p in params]).all(dim=0).tolist()
        raw = []
        for p in params:
            p.grad.nan_to_num_(0.0)
            raw.append(p.grad.clone())
            norm = p.grad.norm(dim=1, keepdim=True)
            p.grad.mul_((max_norm / norm.clamp(min=1e-12)).clamp(max=1.0))
    return finite, raw


@torch.no_grad()
def scaled_step(opt: torch.optim.Optimizer | PoseAdam, params: tuple[torch.Tensor, ...], scale: list[float]) -> None:
    """Step ``opt`` and scale each row's step by ``scale`` (:func:`scale_last_step`): 0 keeps a row where it was
    (momentum would move a stopped start on)."""
    before = [p.detach().clone() for p in params]
    opt.step()
    factors = torch.tensor(scale, device=params[0].device)
    for p, b in zip(params, before):
        scale_last_step(opt, p, b, factors)
