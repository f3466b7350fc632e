"""What pgservice relies on of torch and MLflow's pytorch flavor beyond their public API
(tracking/torch_internals.py) still applies to the installed versions: this fails the day
it stops applying; and a model logged through it is still its own."""

from __future__ import annotations

import pytest

from pgservice.tracking import torch_internals


def test_export_once_applies_to_the_installed_torch_and_mlflow():
    use = torch_internals.export_once_use()
    assert use.applied, use


def test_outside_the_tested_versions_it_is_not_applied(monkeypatch):
    monkeypatch.setitem(torch_internals.TESTED, "torch", ((9, 0), (9, 1)))
    use = torch_internals.export_once_use()
    assert not use.applied and "tested on torch 9.0 up to 9.1" in use.why


def test_a_cached_program_holds_each_later_model_s_weights():
    """Two modules of one architecture: the second export returns the first's program, now
    holding the second's weights (what the swap relies on: ep.state_dict is the module's)."""
    import torch

    from pgservice.engine.policy import export_mlp

    torch_internals._PROGRAMS.clear()
    gen = torch.Generator().manual_seed(0)
    mods = [export_mlp([torch.randn(4, 8, generator=gen), torch.randn(1, 8, generator=gen),
                        torch.randn(8, 2, generator=gen), torch.randn(1, 2, generator=gen)], True) for _ in range(2)]
    x = torch.randn(5, 4, generator=gen)
    with torch_internals.export_once():
        first = torch.export.export(mods[0], (x,))
        second = torch.export.export(mods[1], (x,))
    assert second is first and len(torch_internals._PROGRAMS) == 1
    with torch.no_grad():
        torch.testing.assert_close(second.module()(x), mods[1](x))
    assert torch.export.export.__module__.startswith("torch")  # the real one back


@pytest.mark.parametrize("layer", ["dropout"])
def test_an_unknown_architecture_is_traced_as_usual(layer):
    import torch

    torch_internals._PROGRAMS.clear()
    mod = torch.nn.Sequential(torch.nn.Linear(4, 2), torch.nn.Dropout(0.1)).eval()
    with torch_internals.export_once():
        torch.export.export(mod, (torch.zeros(3, 4),))
    assert torch_internals._PROGRAMS == {}
