"""Batched networks with a leading repetition axis, and the report's exploration rule.

A BatchedMLP holds R independent MLPs as tensors [R, in, out]; one Adam over them is R
independent Adams (Adam is elementwise). Rollouts run the forward pass in numpy
(NumpyPolicy, one per rollout) on views of the same memory.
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

    @property
    def repetitions(self) -> int:
        return self.params[0].shape[0]

    def forward(self, x: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        """x [R, B, in] -> [R, B, out] with autograd; with rows, the networks of those rows only."""
        params = self.params if rows is None else [p[rows] for p in self.params]
        n_layers = len(params) // 2
        for i in range(n_layers):
            x = torch.baddbmm(params[2 * i + 1], x, params[2 * i])
            if i < n_layers - 1:
                x = torch.relu(x)
        return x

    def numpy_policy(self, rows: slice = slice(None)) -> NumpyPolicy:
        """The networks of `rows` as of this moment, for one rollout (numpy, no autograd)."""
        return NumpyPolicy([a[rows] for a in self._np])

    def keep(self, rows: Sequence[int]) -> None:
        """Drop every repetition not in rows (finished repetitions stop costing compute)."""
        index = torch.as_tensor(list(rows), dtype=torch.long)
        self.params = [p.detach()[index].clone().requires_grad_() for p in self.params]
        self._np = [p.detach().numpy() for p in self.params]

    def replace(self, tensors: Sequence[torch.Tensor]) -> None:
        """Take these tensors (e.g. from a checkpoint) as the parameters, batch size included."""
        self.params = [t.detach().clone().requires_grad_() for t in tensors]
        self._np = [p.detach().numpy() for p in self.params]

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


class NumpyPolicy:
    """A BatchedMLP's forward pass in numpy for a rollout, built for batches of a few hundred.

    The rollout calls it once per vector-env step, so the per-call cost is what matters:
    output buffers are reused per input shape (a returned array is valid until the next
    call) and, for two outputs, gap() folds the last layer into one column, w1 - w0, since
    the two-action rule needs only l1 - l0. The weights are those of construction time
    (the gap column is a copy): build one per rollout.
    """

    def __init__(self, tensors: Sequence[np.ndarray]) -> None:
        self.weights = list(tensors[0::2])  # [R, in, out]
        self.biases = list(tensors[1::2])  # [R, 1, out]
        # The first layer with its bias as one more input row, for inputs that carry a
        # column of ones (the rollout's observation buffer): one matmul instead of two ops.
        self.folded = np.concatenate([self.weights[0], self.biases[0]], axis=1)  # [R, in+1, h]
        self.two_actions = self.weights[-1].shape[-1] == 2
        if self.two_actions:
            w, b = self.weights[-1], self.biases[-1]
            self.gap_weight = np.ascontiguousarray(w[..., 1:] - w[..., :1])  # [R, hidden, 1]
            self.gap_bias = b[..., 1:] - b[..., :1]  # [R, 1, 1]
        self._buffers: dict[tuple, list[np.ndarray]] = {}

    def _hidden(self, x: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        """The last hidden layer's output; bufs: one per hidden layer, then the gap column
        [R, B, 1] and the logits [R, B, out]."""
        bufs = self._buffers.get(x.shape)
        if bufs is None:
            r, b, _ = x.shape
            sizes = [w.shape[-1] for w in self.weights[:-1]] + [1, self.weights[-1].shape[-1]]
            bufs = self._buffers[x.shape] = [np.empty((r, b, k), dtype=np.float32) for k in sizes]
        if len(self.weights) == 1 and x.shape[-1] == self.weights[0].shape[-2] + 1:
            x = x[..., :-1]  # no hidden layer: the output layer takes the plain input
        h = x
        for i, (w, bias, out) in enumerate(zip(self.weights[:-1], self.biases[:-1], bufs)):
            if i == 0 and h.shape[-1] == w.shape[-2] + 1:
                np.matmul(h, self.folded, out=out)
            else:
                np.matmul(h, w, out=out)
                out += bias
            np.maximum(out, 0.0, out=out)
            h = out
        return h, bufs

    def logits(self, x: np.ndarray) -> np.ndarray:
        """x [R, B, in] -> logits [R, B, out]."""
        h, bufs = self._hidden(x)
        out = bufs[-1]
        np.matmul(h, self.weights[-1], out=out)
        out += self.biases[-1]
        return out

    def gap(self, x: np.ndarray) -> np.ndarray:
        """x [R, B, in] or, with a column of ones appended, [R, B, in+1] -> l1 - l0 [R, B]."""
        h, bufs = self._hidden(x)
        out = bufs[-2]
        np.matmul(h, self.gap_weight, out=out)
        out += self.gap_bias
        return out[..., 0]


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
