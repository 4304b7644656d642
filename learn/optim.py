"""The silos' optimizers: Adam and plain SGD, step for step the arithmetic of torch.optim's
single-tensor (CPU) paths, without torch.optim.

Why not torch.optim: constructing any ``torch.optim.Optimizer`` imports ``torch._dynamo``
(its decorators do, lazily), 2.5-2.9 s of CPU in every process that trains, on the critical
path of a run's start-up. These two need nothing of it. The checkpoint form is
``torch.optim``'s ``state_dict`` (``state`` by parameter index, ``param_groups`` with the
hyper-parameters), so checkpoints written before this module load unchanged.

Same numbers: the updates below are torch 2.13's ``_single_tensor_adam`` and
``_single_tensor_sgd`` with amsgrad, maximize, capturable and differentiable off, in the same
operation order (pinned by tests/learn/test_optim.py against torch.optim, and by the recorded
backbone hashes of tests/launch/test_same_hashes.py).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import torch

ADAM_GROUP = {"betas": (0.9, 0.999), "eps": 1e-8, "amsgrad": False, "maximize": False, "foreach": None,
              "capturable": False, "differentiable": False, "fused": None, "decoupled_weight_decay": False}
SGD_GROUP = {"momentum": 0, "dampening": 0, "nesterov": False, "maximize": False, "foreach": None,
             "differentiable": False, "fused": None}


class _Optimizer:
    """One parameter group; ``state[index]`` holds each parameter's slots (tensors)."""

    kind = ""
    fixed: dict[str, Any] = {}

    def __init__(self, params: Iterable[torch.nn.Parameter], lr: float, weight_decay: float = 0.0) -> None:
        self.params = [p for p in params]
        if not self.params:
            raise ValueError(f"{self.kind}: no parameters to optimise")
        self.lr = float(lr)
        self.weight_decay = weight_decay
        self.state: dict[int, dict[str, torch.Tensor]] = {}

    def zero_grad(self, set_to_none: bool = True) -> None:
        for p in self.params:
            if set_to_none:
                p.grad = None
            elif p.grad is not None:
                p.grad.detach_().zero_()

    @property
    def param_groups(self) -> list[dict[str, Any]]:
        return [{"lr": self.lr, "weight_decay": self.weight_decay, **self.fixed,
                 "params": list(range(len(self.params)))}]

    def state_dict(self) -> dict[str, Any]:
        return {"state": {i: dict(slots) for i, slots in self.state.items()}, "param_groups": self.param_groups}

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:
        """Restore the slots and the group's lr / weight decay; raises ValueError on a mismatch."""
        groups = state_dict["param_groups"]
        if len(groups) != 1 or len(groups[0]["params"]) != len(self.params):
            raise ValueError(f"{self.kind} state: {[len(g['params']) for g in groups]} parameters in "
                             f"{len(groups)} group(s), this optimizer has {len(self.params)} in one")
        for key, value in self.fixed.items():
            saved = groups[0].get(key, value)
            if (list(saved) if isinstance(saved, (list, tuple)) else saved) != \
                    (list(value) if isinstance(value, tuple) else value):
                raise ValueError(f"{self.kind} state: {key} = {saved!r}, this optimizer has {value!r}")
        self.lr = float(groups[0]["lr"])
        self.weight_decay = groups[0]["weight_decay"]
        state: dict[int, dict[str, torch.Tensor]] = {}
        for index, slots in state_dict["state"].items():
            param = self.params[int(index)]
            state[int(index)] = {name: value.to(dtype=torch.float32, device="cpu") if name == "step"
                                 else value.to(dtype=param.dtype, device=param.device)
                                 for name, value in slots.items()}
        self.state = state


class Adam(_Optimizer):
    """Adam (Kingma and Ba), L2 weight decay added to the gradient as torch.optim.Adam does."""

    kind = "adam"
    fixed = ADAM_GROUP

    @torch.no_grad()
    def step(self) -> None:
        beta1, beta2 = self.fixed["betas"]
        eps = self.fixed["eps"]
        for i, param in enumerate(self.params):
            if param.grad is None:
                continue
            grad = param.grad
            slots = self.state.get(i)
            if slots is None:
                slots = self.state[i] = {
                    "step": torch.tensor(0.0, dtype=torch.float32),
                    "exp_avg": torch.zeros_like(param, memory_format=torch.preserve_format),
                    "exp_avg_sq": torch.zeros_like(param, memory_format=torch.preserve_format)}
            step_t, exp_avg, exp_avg_sq = slots["step"], slots["exp_avg"], slots["exp_avg_sq"]
            step_t += 1
            if self.weight_decay != 0:
                grad = grad.add(param, alpha=self.weight_decay)
            exp_avg.lerp_(grad, 1 - beta1)
            exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
            step = step_t.item()
            bias_correction1 = 1 - beta1 ** step
            bias_correction2 = 1 - beta2 ** step
            step_size = self.lr / bias_correction1
            denom = (exp_avg_sq.sqrt() / bias_correction2 ** 0.5).add_(eps)
            param.addcdiv_(exp_avg, denom, value=-step_size)


class SGD(_Optimizer):
    """SGD, plain (SCAFFOLD's and DSGT's analysed setting) or with heavy-ball momentum
    (``momentum`` > 0, no dampening, no Nesterov: torch.optim.SGD's defaults, the setting these
    methods usually run with); L2 weight decay on the gradient. The momentum buffer is the
    silo's own state, kept across rounds like Adam's moments."""

    kind = "sgd"

    def __init__(self, params: Iterable[torch.nn.Parameter], lr: float, weight_decay: float = 0.0,
                 momentum: float = 0.0) -> None:
        super().__init__(params, lr, weight_decay)
        if not 0.0 <= momentum < 1.0:
            raise ValueError(f"sgd: momentum must lie in [0, 1), got {momentum!r}")
        self.fixed = {**SGD_GROUP, "momentum": momentum or 0}  # 0 as torch.optim writes it: old checkpoints load

    @torch.no_grad()
    def step(self) -> None:
        momentum = self.fixed["momentum"]
        for i, param in enumerate(self.params):
            if param.grad is None:
                continue
            grad = param.grad
            if self.weight_decay != 0:
                grad = grad.add(param, alpha=self.weight_decay)
            if momentum != 0:
                slots = self.state.get(i)
                if slots is None:
                    buf = torch.clone(grad).detach()
                    self.state[i] = {"momentum_buffer": buf}
                else:
                    buf = slots["momentum_buffer"]
                    buf.mul_(momentum).add_(grad)
                grad = buf
            param.add_(grad, alpha=-self.lr)


Optimizer = Adam | SGD
