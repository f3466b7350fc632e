"""A batched network with the optimiser that trains it: the two travel together.

A Learner is a BatchedMLP (R networks as [R, ...] tensors), its Adam (elementwise, so one
Adam over the batch is R independent Adams; engine/adam.py: torch's update, without the
torch._dynamo import of torch.optim's class) and, for a Gaussian actor with a learned std, a
state-independent log-std [R, 1, A]. Dropping finished repetitions (`keep`) and checkpoints
(`state_dict`) take the optimiser state with the weights.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from pgservice.engine.adam import Adam
from pgservice.engine.policy import BatchedMLP


class Learner:
    def __init__(self, net: BatchedMLP, lr: float, log_std: np.ndarray | None = None) -> None:
        """log_std: [A] initial value of a learned log-std (the same for every repetition)."""
        self.net = net
        self.lr = float(lr)
        self.log_std: torch.Tensor | None = None
        if log_std is not None:
            init = torch.as_tensor(np.asarray(log_std, np.float32)).reshape(1, 1, -1)
            self.log_std = init.repeat(net.repetitions, 1, 1).requires_grad_()
        self.opt = Adam(self.params, lr=self.lr)

    @property
    def params(self) -> list[torch.Tensor]:
        return self.net.params + ([self.log_std] if self.log_std is not None else [])

    @property
    def repetitions(self) -> int:
        return self.net.repetitions

    def numpy_policy(self, rows: slice = slice(None)):
        return self.net.numpy_policy(rows)

    def module(self, row: int, softmax: bool):
        return self.net.module(row, softmax)

    def zero_grad(self) -> None:
        self.opt.zero_grad()

    def step(self) -> None:
        self.opt.step()

    def finite(self) -> np.ndarray:
        """[R] bool: every parameter of the repetition is finite."""
        ok = self.net.finite()
        if self.log_std is not None:
            ok &= torch.isfinite(self.log_std.detach()).reshape(self.repetitions, -1).all(1).numpy()
        return ok

    def std(self) -> np.ndarray | None:
        """[R, A] the learned std, or None."""
        return None if self.log_std is None else self.log_std.detach().exp()[:, 0].numpy().astype(np.float64)

    def keep(self, rows: Sequence[int]) -> None:
        """Drop every repetition not in rows, from the weights and from Adam's moments."""
        old_state = [self.opt.state.get(p, {}) for p in self.params]
        index = torch.as_tensor(list(rows), dtype=torch.long)
        self.net.keep(rows)
        if self.log_std is not None:
            self.log_std = self.log_std.detach()[index].clone().requires_grad_()
        self.opt = Adam(self.params, lr=self.lr)
        for p, st in zip(self.params, old_state):
            if st:
                self.opt.state[p] = {
                    "step": st["step"].clone(),
                    "exp_avg": st["exp_avg"][index].clone(),
                    "exp_avg_sq": st["exp_avg_sq"][index].clone(),
                }

    def state_dict(self) -> dict[str, Any]:
        return {"weights": self.net.state_dict(),
                "log_std": None if self.log_std is None else self.log_std.detach().clone(),
                "opt": self.opt.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.net.replace(state["weights"])
        if state.get("log_std") is not None:
            self.log_std = state["log_std"].detach().clone().requires_grad_()
        self.opt = Adam(self.params, lr=self.lr)
        self.opt.load_state_dict(state["opt"])
