"""engine/adam.py: torch's Adam update without torch.optim's class gives the same bits."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from pgservice.engine.adam import Adam


def _params(seed: int) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    shapes = [(3, 5, 16), (3, 1, 16), (3, 16, 2), (3, 1, 2)]
    return [torch.randn(s, generator=g).requires_grad_() for s in shapes]


def _clone(params: list[torch.Tensor]) -> list[torch.Tensor]:
    return [p.detach().clone().requires_grad_() for p in params]


def _grads(params: list[torch.Tensor], step: int) -> None:
    g = torch.Generator().manual_seed(1000 + step)
    for i, p in enumerate(params):
        # Now and then a parameter has no gradient: Adam skips it (and makes its state later).
        p.grad = None if (step + i) % 7 == 3 else torch.randn(p.shape, generator=g) * (10.0 ** (i - 2))


def _same(ours: Adam, theirs: torch.optim.Adam, a: list[torch.Tensor], b: list[torch.Tensor]) -> None:
    for p, q in zip(a, b):
        assert torch.equal(p, q)
    mine, other = ours.state_dict(), theirs.state_dict()
    assert mine["param_groups"] == other["param_groups"]
    assert set(mine["state"]) == set(other["state"])
    for i in mine["state"]:
        assert set(mine["state"][i]) == set(other["state"][i])
        for k in mine["state"][i]:
            assert mine["state"][i][k].dtype == other["state"][i][k].dtype
            assert torch.equal(mine["state"][i][k], other["state"][i][k]), (i, k)


@pytest.mark.parametrize("lr", [1e-3, 0.05])
def test_the_update_is_torch_s_adam_bit_for_bit_through_checkpoints_both_ways(lr):
    a = _params(0)
    b = _clone(a)
    ours, theirs = Adam(a, lr), torch.optim.Adam(b, lr=lr)
    for step in range(40):
        _grads(a, step)
        _grads(b, step)
        ours.step()
        theirs.step()
        ours.zero_grad()
        theirs.zero_grad(set_to_none=True)
        assert all(p.grad is None for p in a)
        _same(ours, theirs, a, b)
        if step == 12:  # torch's checkpoint into ours, ours into torch's
            state = theirs.state_dict()
            ours = Adam(a, lr)
            ours.load_state_dict(state)
            theirs_state = Adam(a, lr)
            theirs_state.load_state_dict(ours.state_dict())
            fresh = torch.optim.Adam(b, lr=lr)
            fresh.load_state_dict(theirs_state.state_dict())
            theirs = fresh
            _same(ours, theirs, a, b)


def test_a_state_that_does_not_fit_is_refused():
    ours = Adam(_params(1), 1e-3)
    other = torch.optim.Adam(_params(2)[:2], lr=1e-3)
    with pytest.raises(ValueError, match="does not match"):
        ours.load_state_dict(other.state_dict())


def test_training_does_not_import_torch_dynamo():
    """The reason for the class: torch.optim's Optimizer imports torch._dynamo (~1.4 s)."""
    code = (
        "import sys\n"
        "from pgservice.engine.config import TrainConfig\n"
        "from pgservice.engine.trainer import Trainer\n"
        "for algo in ('reinforce', 'actor-critic'):\n"
        "    t = Trainer(TrainConfig(algo=algo, repetitions=2, budget=200))\n"
        "    t.run()\n"
        "    t = Trainer(TrainConfig(algo=algo, repetitions=2, budget=200, env='Pendulum-v1', action_std='learned'))\n"
        "    t.step(); t.load_state_dict(t.state_dict()); t.step()\n"
        "print('torch._dynamo' in sys.modules, 'torch' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["False", "True"]
