"""Batched networks with a leading repetition axis, and the report's exploration rule.

A BatchedMLP holds R independent MLPs as tensors [R, in, out]; one Adam over them is R
independent Adams (Adam is elementwise). Rollouts run the forward pass in numpy on views
of the same memory, so an optimiser step is seen by the next rollout without copies.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn


class BatchedMLP:
    """R MLPs obs -> hidden (ReLU) -> out, parameters shaped [R, in, out] and [R, 1, out]."""

    def __init__(self, sizes: Sequence[int], seeds: Sequence[int], stream: int) -> None:
        self.sizes = tuple(int(s) for s in sizes)
        weights, biases = [], []
        for fan_in, fan_out in zip(self.sizes[:-1], self.sizes[1:]):
            w = torch.empty(len(seeds), fan_in, fan_out)
            b = torch.empty(len(seeds), 1, fan_out)
            weights.append(w)
            biases.append(b)
        # nn.Linear's default init, U(-1/sqrt(fan_in), 1/sqrt(fan_in)), drawn per repetition
        # from its own generator so a repetition's initial weights depend on its seed alone.
        for r, seed in enumerate(seeds):
            gen = torch.Generator().manual_seed(int(seed) * 7919 + stream)
            for w, b in zip(weights, biases):
                bound = 1.0 / math.sqrt(w.shape[1])
                w[r].uniform_(-bound, bound, generator=gen)
                b[r].uniform_(-bound, bound, generator=gen)
        self.params: list[torch.Tensor] = []
        for w, b in zip(weights, biases):
            self.params += [w.requires_grad_(), b.requires_grad_()]
        self._np = [p.detach().numpy() for p in self.params]
        self._buffers: dict = {}
        self._folded_version: tuple | None = None

    @property
    def repetitions(self) -> int:
        return self.params[0].shape[0]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [R, B, in] -> [R, B, out] with autograd."""
        n_layers = len(self.params) // 2
        for i in range(n_layers):
            x = torch.baddbmm(self.params[2 * i + 1], x, self.params[2 * i])
            if i < n_layers - 1:
                x = torch.relu(x)
        return x

    def forward_numpy(self, x: np.ndarray, rows: slice = slice(None)) -> np.ndarray:
        """The same forward pass without autograd, in numpy: x [R', B, in] -> [R', B, out].

        The rollout calls this every step, so it is built for small batches: the first
        layer's bias is folded into its weights (x gets a column of ones; refreshed when an
        optimiser step changed the parameters) and output buffers are reused per input
        shape. The returned array is valid until the next call with the same shape.
        """
        version = tuple(p._version for p in self.params)
        if version != self._folded_version:
            w1, b1 = self._np[0], self._np[1]
            self._folded = np.concatenate([w1, b1], axis=1)  # [R, in+1, hidden]
            self._folded_version = version
        key = (x.shape, rows.start, rows.stop)
        bufs = self._buffers.get(key)
        if bufs is None:
            r, b, d = x.shape
            xa = np.ones((r, b, d + 1), dtype=np.float32)
            outs = [np.empty((r, b, self._np[2 * i].shape[-1]), dtype=np.float32) for i in range(len(self._np) // 2)]
            bufs = self._buffers[key] = (xa, outs)
        xa, outs = bufs
        xa[..., :-1] = x
        n_layers = len(self._np) // 2
        out = outs[0]
        np.matmul(xa, self._folded[rows], out=out)
        for i in range(1, n_layers):
            np.maximum(out, 0.0, out=out)
            nxt = outs[i]
            np.matmul(out, self._np[2 * i][rows], out=nxt)
            nxt += self._np[2 * i + 1][rows]
            out = nxt
        return out

    def keep(self, rows: Sequence[int]) -> None:
        """Drop every repetition not in rows (finished repetitions stop costing compute)."""
        index = torch.as_tensor(list(rows), dtype=torch.long)
        self.params = [p.detach()[index].clone().requires_grad_() for p in self.params]
        self._np = [p.detach().numpy() for p in self.params]
        self._buffers = {}
        self._folded_version = None

    def replace(self, tensors: Sequence[torch.Tensor]) -> None:
        """Take these tensors (e.g. from a checkpoint) as the parameters, batch size included."""
        self.params = [t.detach().clone().requires_grad_() for t in tensors]
        self._np = [p.detach().numpy() for p in self.params]
        self._buffers = {}
        self._folded_version = None

    def finite(self) -> np.ndarray:
        """[R] bool: every parameter of the repetition is finite."""
        ok = np.ones(self.repetitions, dtype=bool)
        for p in self._np:
            ok &= np.isfinite(p).reshape(p.shape[0], -1).all(axis=1)
        return ok

    def module(self, row: int, softmax: bool) -> nn.Module:
        """Repetition `row` as a plain torch module (what MLflow logs and users load)."""
        return export_mlp([p.detach()[row] for p in self.params], softmax)

    def state_dict(self) -> list[torch.Tensor]:
        return [p.detach().clone() for p in self.params]



class ExportedMLP(nn.Sequential):
    """An MLP of nn.Linear layers; with softmax it maps observations to action probabilities."""


def export_mlp(tensors: Sequence[torch.Tensor], softmax: bool) -> nn.Module:
    layers: list[nn.Module] = []
    n_layers = len(tensors) // 2
    for i in range(n_layers):
        w, b = tensors[2 * i], tensors[2 * i + 1]
        linear = nn.Linear(w.shape[0], w.shape[1])
        with torch.no_grad():
            linear.weight.copy_(w.T)
            linear.bias.copy_(b.reshape(-1))
        layers.append(linear)
        if i < n_layers - 1:
            layers.append(nn.ReLU())
    if softmax:
        layers.append(nn.Softmax(dim=-1))
    return ExportedMLP(*layers).eval()


def softmax_numpy(logits: np.ndarray) -> np.ndarray:
    z = logits - logits.max(axis=-1, keepdims=True)
    np.exp(z, out=z)
    z /= z.sum(axis=-1, keepdims=True)
    return z


def explore_probabilities(
    probs: np.ndarray, sigma: np.ndarray | float, noise: np.ndarray
) -> np.ndarray:
    """Report §2.1 / SPEC.md: add g ~ N(0, sigma) to the probabilities, clip negatives to 0.

    `noise` is standard normal of probs' shape; sigma broadcasts against it (one per
    repetition as [R, 1, 1]). Returns unnormalised weights; a row whose weights all clip
    to zero falls back to the clean probabilities (a departure the report does not cover).
    """
    noisy = probs + np.asarray(sigma) * noise
    np.maximum(noisy, 0.0, out=noisy)
    dead = noisy.sum(axis=-1, keepdims=True) <= 0.0
    if dead.any():
        noisy = np.where(dead, probs, noisy)
    return noisy


def sample_actions(weights: np.ndarray, uniform: np.ndarray) -> np.ndarray:
    """Inverse-CDF sampling from unnormalised weights [..., A] with uniforms [...] in [0, 1)."""
    cdf = np.cumsum(weights, axis=-1)
    threshold = uniform * cdf[..., -1]
    actions = (cdf <= threshold[..., None]).sum(axis=-1)
    return np.minimum(actions, weights.shape[-1] - 1)
