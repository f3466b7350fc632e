"""The one place pgservice relies on torch (and MLflow's pytorch flavor) beyond their public API.

- `export_once`: while MLflow saves a model, `torch.export.export` (which
  `mlflow.pytorch.save_model(serialization_format="pt2")` calls by that name) traces each
  architecture once per process. An exported program holds the traced module's own
  parameters (`ep.state_dict` is them), so a later model of the same architecture (layer
  shapes, activations, softmax, example and dynamic shapes) has its weights copied into that
  module and gets the same program, now holding its weights: `torch.export.save` then writes
  what tracing it would have. Measured (benchmarks/RESULTS.md, session 21): the README's main
  job 101.7 s with it, 107.3 s without (5 alternating pairs, median ratio 1.044), a cost per
  model, so per trial core. Anything the check below does not recognise is traced as usual.

`TESTED` is the range of torch and MLflow versions this was read and tested against;
`export_once_use()` says whether it applies (the versions, and MLflow's flavor still calling
`torch.export.export`), which export_once logs once; tests/unit/test_torch_internals.py fails
as soon as it stops applying. Not applied, every model is traced (the public path).
"""

from __future__ import annotations

import functools
import importlib.metadata
import logging
from collections.abc import Iterator
from contextlib import contextmanager

from pgservice.errors import one_line
from pgservice.internals import Use, minor_version

log = logging.getLogger("pgservice.torch_internals")

TESTED = {"torch": ((2, 13), (2, 14)), "mlflow": ((3, 18), (3, 19))}  # [from, to)

# torch.export's programs by architecture, for this process (the tracking writer's).
_PROGRAMS: dict[tuple, tuple] = {}
_REPORTED: set[str] = set()


def export_once_use() -> Use:
    name = "torch.export traced once per architecture"
    for package, (low, high) in TESTED.items():
        if not low <= minor_version(package) < high:
            return Use(name, False, f"tested on {package} {low[0]}.{low[1]} up to {high[0]}.{high[1]}")
    try:
        import inspect

        import mlflow.pytorch
        import torch.export

        if "torch.export.export(" not in inspect.getsource(mlflow.pytorch.save_model):
            return Use(name, False, "MLflow's pytorch flavor does not call torch.export.export")
        if not callable(getattr(torch.export, "export", None)):
            return Use(name, False, "torch.export.export is gone")
    except Exception as err:  # noqa: BLE001 - a read that fails: not applied
        return Use(name, False, one_line(err, 120))
    return Use(name, True)


def _report(use: Use) -> Use:
    if use.name not in _REPORTED:
        _REPORTED.add(use.name)
        versions = ", ".join(f"{p} {importlib.metadata.version(p)}" for p in TESTED)
        use.report(log, versions, "every model is traced")
    return use


@functools.cache
def _export_once_applies() -> bool:
    return _report(export_once_use()).applied  # read once a process


@contextmanager
def export_once() -> Iterator[None]:
    """While MLflow saves a model: torch.export traces each architecture once per process."""
    if not _export_once_applies():
        yield
        return
    import torch

    real = torch.export.export

    def export(mod, args, *rest, **kw):
        key = (_architecture(mod), tuple((tuple(a.shape), str(a.dtype)) for a in args), repr(rest),
               repr(sorted(kw.items())))
        hit = _PROGRAMS.get(key) if key[0] is not None else None
        if hit is not None:
            template, program = hit
            with torch.no_grad():
                for (_, mine), (_, theirs) in zip(template.named_parameters(), mod.named_parameters(), strict=True):
                    mine.copy_(theirs)
            return program
        program = real(mod, args, *rest, **kw)
        if key[0] is not None and _holds_parameters(program, mod):
            _PROGRAMS[key] = (mod, program)
        return program

    torch.export.export = export
    try:
        yield
    finally:
        torch.export.export = real


def _architecture(module) -> tuple | None:
    """What makes two exported MLPs trace alike: the layers' classes and shapes; None for
    anything but Linear, ReLU, Tanh and Softmax layers of an eval-mode module."""
    import torch

    if module.training:
        return None
    parts = []
    for layer in module.children():
        if type(layer) is torch.nn.Linear:
            parts.append((torch.nn.Linear, layer.in_features, layer.out_features, layer.bias is not None,
                          str(layer.weight.dtype)))
        elif type(layer) in (torch.nn.ReLU, torch.nn.Tanh):
            parts.append((type(layer),))
        elif type(layer) is torch.nn.Softmax:
            parts.append((torch.nn.Softmax, layer.dim))
        else:
            return None
    return (type(module), tuple(parts)) if parts else None


def _holds_parameters(program, module) -> bool:
    """The program's state is exactly the module's parameters (the same tensors), nothing else."""
    state = program.state_dict
    params = dict(module.named_parameters())
    return (set(state) == set(params) and all(state[k] is params[k] for k in params)
            and not getattr(program, "constants", {}))
