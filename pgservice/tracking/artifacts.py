"""What a repetition run holds besides metrics: validation histograms and the exported models."""

from __future__ import annotations

import time

import numpy as np


def non_limit_histogram(returns: np.ndarray, truncated: np.ndarray, title: str):
    """A matplotlib figure of the returns of episodes that ended before the time limit."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    short = returns[~truncated]
    if short.size:
        ax.hist(short, bins=min(50, max(5, short.size // 4)), color="tab:blue", alpha=0.8)
    ax.set_title(f"{title}: {short.size} of {returns.size} episodes below the time limit")
    ax.set_xlabel("validation return")
    ax.set_ylabel("episodes")
    fig.tight_layout()
    return fig


def return_histogram(returns: np.ndarray, threshold: float, title: str):
    """A matplotlib figure of every validation return, the passing threshold marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.hist(returns, bins=min(50, max(5, returns.size // 4)), color="tab:blue", alpha=0.8)
    ax.axvline(threshold, color="tab:red", ls="--", lw=1.2, label=f"threshold {threshold:g}")
    ax.axvline(float(np.mean(returns)), color="black", lw=1.0, label=f"mean {np.mean(returns):.1f}")
    ax.set_title(f"{title}: {returns.size} episodes, {(returns >= threshold).mean():.0%} at or above the threshold")
    ax.set_xlabel("validation return")
    ax.set_ylabel("episodes")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def log_torch_model(tracking_uri: str, run_id: str, name: str, tensors, softmax: bool,
                    metrics: dict[str, float] | None = None) -> str:
    """Log an exported MLP as an MLflow pytorch model of run_id; returns its model URI.

    The logged model is made in the run's own experiment (MLflow would put a model logged by
    run id into the active experiment, `Default` in a process that never set one), carries the
    run's params, is linked to the run as one of its outputs, and holds `metrics` (the
    repetition's final validation figures) as its own.
    """
    import mlflow
    import mlflow.pytorch
    import torch
    from mlflow.entities import LoggedModelOutput, Metric

    from pgservice.engine.policy import export_mlp

    module = export_mlp(tensors, softmax)
    # Several rows keep the exported batch dimension dynamic (one row would fix it at 1).
    example = np.zeros((8, tensors[0].shape[0]), dtype=np.float32)
    mlflow.set_tracking_uri(tracking_uri)
    client = mlflow.MlflowClient(tracking_uri)
    run = client.get_run(run_id)
    model = mlflow.initialize_logged_model(name=name, source_run_id=run_id, experiment_id=run.info.experiment_id,
                                           params=dict(run.data.params), model_type="pgservice-" + name)
    info = mlflow.pytorch.log_model(
        module,
        name=name,
        model_id=model.model_id,
        input_example=example,
        pip_requirements=[f"torch=={torch.__version__.split('+')[0]}"],
        serialization_format="pt2",  # a torch.export program, not a pickle (README: secure defaults)
    )
    client.log_outputs(run_id, [LoggedModelOutput(model.model_id, step=0)])
    if metrics:
        ts = int(time.time() * 1000)
        client.log_batch(run_id, metrics=[Metric(k, float(v), ts, 0, model_id=model.model_id)
                                          for k, v in metrics.items()])
    return info.model_uri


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
