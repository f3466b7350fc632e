"""torch's Adam update over a list of tensors, without torch.optim.Optimizer's class.

`torch.optim.Optimizer` imports `torch._dynamo` when it is constructed (add_param_group) and
at every step (`_use_grad_for_differentiable`), whether or not anything is compiled: ~1.4 s
of each process that trains (a `train` command, each sweep worker's first trial), on the
critical path. The engine never compiles, so `Adam` here keeps the optimiser's state itself
and calls torch's own update, `torch.optim.adam.adam`, with the arguments
`torch.optim.Adam.step` passes it for the defaults of `torch.optim.Adam`'s signature: the
same update in the same order, so the same bits (tests/unit/test_adam.py steps both side by
side, through dropped rows and checkpoints).

`state` maps each parameter to {"step", "exp_avg", "exp_avg_sq"}, made as Adam makes them
at a parameter's first step; `state_dict()` is `torch.optim.Adam.state_dict()`'s layout and
`load_state_dict` takes either's, so a checkpoint of one loads into the other.
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from typing import Any

import torch
from torch.optim.adam import adam

# torch.optim.Adam's own defaults, as its signature has them (betas, eps, foreach, ...).
DEFAULTS: dict[str, Any] = {
    name: p.default for name, p in inspect.signature(torch.optim.Adam.__init__).parameters.items()
    if name not in ("self", "params", "lr") and p.default is not inspect.Parameter.empty
}


class Adam:
    def __init__(self, params: Sequence[torch.Tensor], lr: float) -> None:
        self.params = list(params)
        self.lr = float(lr)
        self.state: dict[torch.Tensor, dict[str, torch.Tensor]] = {}
        if DEFAULTS.get("amsgrad") or DEFAULTS.get("fused") or DEFAULTS.get("capturable"):
            raise RuntimeError("torch.optim.Adam's defaults changed (amsgrad, fused or capturable): "
                               "pgservice.engine.adam does not follow them")

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    def _new_state(self, p: torch.Tensor) -> dict[str, torch.Tensor]:
        scalar = torch.float64 if torch.get_default_dtype() == torch.float64 else torch.float32
        return {"step": torch.tensor(0.0, dtype=scalar, device="cpu"),
                "exp_avg": torch.zeros_like(p, memory_format=torch.preserve_format),
                "exp_avg_sq": torch.zeros_like(p, memory_format=torch.preserve_format)}

    def step(self) -> None:
        params, grads, avgs, squares, steps = [], [], [], [], []
        has_complex = False
        for p in self.params:
            if p.grad is None:
                continue
            if p.grad.is_sparse:
                raise RuntimeError("Adam does not support sparse gradients")
            has_complex |= torch.is_complex(p)
            state = self.state.get(p)
            if not state:
                state = self.state[p] = self._new_state(p)
            params.append(p)
            grads.append(p.grad)
            avgs.append(state["exp_avg"])
            squares.append(state["exp_avg_sq"])
            steps.append(state["step"])
        beta1, beta2 = DEFAULTS["betas"]
        with torch.no_grad():
            adam(params, grads, avgs, squares, [], steps, amsgrad=False, has_complex=has_complex, beta1=beta1,
                 beta2=beta2, lr=self.lr, weight_decay=DEFAULTS["weight_decay"], eps=DEFAULTS["eps"],
                 maximize=DEFAULTS["maximize"], foreach=DEFAULTS["foreach"], capturable=False,
                 differentiable=DEFAULTS["differentiable"], fused=None, grad_scale=None, found_inf=None,
                 decoupled_weight_decay=DEFAULTS["decoupled_weight_decay"])

    def state_dict(self) -> dict[str, Any]:
        """torch.optim.Adam.state_dict()'s layout: per parameter index its state (the tensors
        themselves, as torch returns them), and the one parameter group."""
        state = {i: dict(self.state[p]) for i, p in enumerate(self.params) if self.state.get(p)}
        group = {"lr": self.lr, **DEFAULTS, "params": list(range(len(self.params)))}
        return {"state": state, "param_groups": [group]}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """A state_dict of this class or of torch.optim.Adam (one group over these parameters)."""
        groups = state_dict["param_groups"]
        if len(groups) != 1 or len(groups[0]["params"]) != len(self.params):
            raise ValueError("the optimiser state does not match the parameters")
        index = {saved: p for saved, p in zip(groups[0]["params"], self.params)}
        self.lr = float(groups[0]["lr"])
        self.state = {}
        for saved, values in state_dict["state"].items():
            p = index[int(saved)]
            self.state[p] = {k: (v.detach().clone() if k == "step" else v.detach().to(dtype=p.dtype, device=p.device)
                                 .clone()) for k, v in values.items()}
