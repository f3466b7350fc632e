"""What a repetition run holds besides metrics: validation histograms and the exported models."""

from __future__ import annotations

import os
import tempfile
import threading
import time

import numpy as np

from pgservice.tracking.torch_internals import export_once

# torch.export is not thread-safe ("Refusing to stomp on existing FakeTensor reducer" when two
# threads export at once): a model's local save holds this; its requests do not.
_SAVING = threading.Lock()


def _histogram_axes():
    """A 6 x 3.5 in figure and its axes, with fixed margins (no tight_layout, which cost a
    validation more than drawing it) and no pyplot (nothing to close, no global state)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 3.5))
    fig.subplots_adjust(left=0.11, right=0.97, bottom=0.14, top=0.9)
    return fig, fig.add_subplot()


def _hist(ax, values: np.ndarray) -> None:
    # One filled outline, not a patch per bin: the same picture (the bins touch, unedged).
    ax.hist(values, bins=min(50, max(5, values.size // 4)), color="tab:blue", alpha=0.8, histtype="stepfilled", lw=0)


def non_limit_histogram(returns: np.ndarray, truncated: np.ndarray, title: str):
    """A matplotlib figure of the returns of episodes that ended before the time limit."""
    fig, ax = _histogram_axes()
    short = returns[~truncated]
    if short.size:
        _hist(ax, short)
    ax.set_title(f"{title}: {short.size} of {returns.size} episodes below the time limit")
    ax.set_xlabel("validation return")
    ax.set_ylabel("episodes")
    return fig


def return_histogram(returns: np.ndarray, threshold: float, title: str):
    """A matplotlib figure of every validation return, the passing threshold marked."""
    fig, ax = _histogram_axes()
    _hist(ax, returns)
    ax.axvline(threshold, color="tab:red", ls="--", lw=1.2, label=f"threshold {threshold:g}")
    ax.axvline(float(np.mean(returns)), color="black", lw=1.0, label=f"mean {np.mean(returns):.1f}")
    ax.set_title(f"{title}: {returns.size} episodes, {(returns >= threshold).mean():.0%} at or above the threshold")
    ax.set_xlabel("validation return")
    ax.set_ylabel("episodes")
    ax.legend(fontsize=8)
    return fig


def log_torch_model(tracking_uri: str, run_id: str, name: str, tensors, softmax: bool,
                    metrics: dict[str, float] | None = None,
                    known: tuple[str, dict[str, str]] | None = None) -> tuple[str, list]:
    """Log an exported MLP as an MLflow pytorch model of run_id; returns its model URI and
    the model's metrics (MLflow Metric entities of the run carrying the model's id), for the
    caller to log with the run's next log_batch.

    The logged model is made in the run's own experiment (MLflow would put a model logged by
    run id into the active experiment, `Default` in a process that never set one), carries the
    run's params (known: (experiment id, params), else read from the run), is linked to the
    run as one of its outputs, and holds `metrics` (the repetition's final validation
    figures) as its own once they are logged.
    """
    import mlflow
    import mlflow.pytorch
    import torch
    from mlflow.entities import LoggedModelOutput, LoggedModelStatus, Metric
    from mlflow.models import Model

    from pgservice.engine.policy import export_mlp

    module = export_mlp(tensors, softmax)
    # Several rows keep the exported batch dimension dynamic (one row would fix it at 1).
    example = np.zeros((8, tensors[0].shape[0]), dtype=np.float32)
    mlflow.set_tracking_uri(tracking_uri)
    client = mlflow.MlflowClient(tracking_uri)
    if known is None:
        run = client.get_run(run_id)
        known = (run.info.experiment_id, dict(run.data.params))
    experiment_id, params = known
    model = mlflow.initialize_logged_model(name=name, source_run_id=run_id, experiment_id=experiment_id,
                                           params=dict(params), model_type="pgservice-" + name)
    # What mlflow.pytorch.log_model(model_id=...) does, by the public calls it makes, less its
    # own get_logged_model reads (the model just created, the ModelInfo it returns; the one
    # log_model_artifacts makes for the artifact location stays): the flavor's save_model into
    # a directory, its files into the model's artifacts, the model READY (FAILED if any step
    # fails). The MLmodel is the one log_model writes in a run: the logged model's artifact
    # location, id and source run.
    try:
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "model")
            with _SAVING, export_once():
                mlflow.pytorch.save_model(
                    module,
                    path,
                    mlflow_model=Model(artifact_path=model.artifact_location, run_id=run_id,
                                       model_uuid=model.model_id, model_id=model.model_id),
                    input_example=example,
                    pip_requirements=[f"torch=={torch.__version__.split('+')[0]}"],
                    serialization_format="pt2",  # a torch.export program, not a pickle (README: secure defaults)
                )
            client.log_model_artifacts(model.model_id, path)
    except Exception:
        client.finalize_logged_model(model.model_id, LoggedModelStatus.FAILED)
        raise
    client.finalize_logged_model(model.model_id, LoggedModelStatus.READY)
    client.log_outputs(run_id, [LoggedModelOutput(model.model_id, step=0)])
    ts = int(time.time() * 1000)
    own = [Metric(k, float(v), ts, 0, model_id=model.model_id) for k, v in (metrics or {}).items()]
    return f"models:/{model.model_id}", own


def warm_up(models: bool = True, architectures: list | None = None) -> None:
    """Import matplotlib's figure path and, with models, save an MLP the way log_torch_model
    does into a scratch directory, one of each architecture given ((layer sizes, softmax),
    the models the process will log; else a small one): the first real model or figure of
    this process then costs what the later ones do (torch.export traces an architecture once
    per process: torch_internals.export_once). Any failure is left to the real call."""
    import shutil
    import tempfile

    try:
        import io

        non_limit_histogram(np.array([1.0, 2.0]), np.array([False, False]), "warm-up").savefig(io.BytesIO(),
                                                                                              format="png")
        if not models:
            return
        import mlflow.pytorch
        import torch

        from pgservice.engine.policy import export_mlp

        scratch = tempfile.mkdtemp(prefix="pgservice-warm-")
        try:
            for i, (sizes, softmax) in enumerate(architectures or [((2, 3, 2), True)]):
                tensors = []
                for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
                    tensors += [torch.zeros(fan_in, fan_out), torch.zeros(1, fan_out)]
                with _SAVING, export_once():  # the example as log_torch_model's: 8 rows
                    mlflow.pytorch.save_model(export_mlp(tensors, softmax), f"{scratch}/model{i}",
                                              input_example=np.zeros((8, sizes[0]), dtype=np.float32),
                                              pip_requirements=[f"torch=={torch.__version__.split('+')[0]}"],
                                              serialization_format="pt2")
        finally:
            shutil.rmtree(scratch, ignore_errors=True)
    except Exception:  # noqa: BLE001 - a warm-up, not a write
        pass


def has_softmax(module) -> bool:
    """Whether an exported MLP ends in a softmax (a Discrete actor's probabilities)."""
    import torch

    return isinstance(list(module)[-1], torch.nn.Softmax)


def mlp_tensors(module) -> list:
    """An exported MLP's weights as [W (in, out), b (1, out)] pairs, as BatchedMLP holds them."""
    import torch

    out = []
    for layer in module:
        if isinstance(layer, torch.nn.Linear):
            out += [layer.weight.detach().T.contiguous(), layer.bias.detach().reshape(1, -1).clone()]
    return out
