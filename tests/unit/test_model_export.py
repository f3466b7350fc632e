"""Logged models: each holds its own weights when torch.export traces an architecture once
per process (tracking/torch_internals.py) and after the writer's warm-up
(tracking/artifacts.py), and the writer's ask()/answered() give run ids without waiting
(tracking/writer.py)."""

from __future__ import annotations

import time

import mlflow  # a core dependency (pyproject.toml): never skipped
import numpy as np
import pytest
import torch

from pgservice.tracking import torch_internals


@pytest.fixture()
def store(tmp_path):
    from pgservice.tracking.store import ensure_experiment

    (tmp_path / "mlruns").mkdir()
    uri = f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}"
    return uri, ensure_experiment(uri, "export-test")


def _mlp(seed: int, sizes: tuple[int, ...]) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    out = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        out += [torch.randn(a, b, generator=gen), torch.randn(1, b, generator=gen)]
    return out


def test_every_logged_model_replays_its_own_weights(store):
    from pgservice.engine.policy import export_mlp
    from pgservice.tracking import artifacts

    uri, experiment_id = store
    client = mlflow.MlflowClient(uri)
    torch_internals._PROGRAMS.clear()
    cases = [(0, (4, 64, 2), True), (1, (4, 64, 2), True), (2, (4, 64, 1), False), (3, (4, 64, 2), True),
             (4, (4, 32, 32, 3), True), (5, (4, 64, 1), False), (6, (4, 64, 2), False), (7, (4, 64, 2), False)]
    logged = []
    for seed, sizes, softmax in cases:
        run_id = client.create_run(experiment_id).info.run_id
        tensors = _mlp(seed, sizes)
        logged.append((artifacts.log_torch_model(uri, run_id, "actor", tensors, softmax)[0], tensors, softmax))
    # one trace per architecture: 4-64-2 with and without softmax, 4-64-1, 4-32-32-3 softmax
    assert len(torch_internals._PROGRAMS) == 4
    rng = np.random.default_rng(0)
    mlflow.set_tracking_uri(uri)
    for model_uri, tensors, softmax in logged:
        loaded = mlflow.pytorch.load_model(model_uri)
        source = export_mlp(tensors, softmax)
        for batch in (1, 5, 37):  # the batch dimension stays dynamic
            x = torch.as_tensor(rng.normal(size=(batch, 4)).astype(np.float32))
            with torch.no_grad():
                np.testing.assert_allclose(loaded(x).numpy(), source(x).numpy(), rtol=1e-6, atol=1e-6)


def test_a_logged_model_is_ready_linked_to_its_run_and_loads_as_mlflow_logs_it(store, monkeypatch):
    """log_torch_model makes by public calls what mlflow.pytorch.log_model(model_id=...) makes,
    without its two reads of the model it just created: a READY logged model in the run's
    experiment with the run's params, an output of the run, whose MLmodel names it and its
    run, loadable as a pytorch model and as a pyfunc with a dynamic batch."""
    from pgservice.tracking import artifacts

    uri, experiment_id = store
    client = mlflow.MlflowClient(uri)
    run_id = client.create_run(experiment_id).info.run_id
    reads = []
    real = mlflow.MlflowClient.get_logged_model
    monkeypatch.setattr(mlflow.MlflowClient, "get_logged_model",
                        lambda self, model_id: reads.append(model_id) or real(self, model_id))
    model_uri, metrics = artifacts.log_torch_model(uri, run_id, "actor", _mlp(0, (4, 64, 2)), True,
                                                   {"validation_mean": 480.0}, (experiment_id, {"gamma": "0.99"}))
    assert reads == []
    model_id = model_uri.removeprefix("models:/")
    model = client.get_logged_model(model_id)
    assert (str(model.status), model.source_run_id, model.experiment_id, model.params) == \
        ("READY", run_id, experiment_id, {"gamma": "0.99"})
    assert [o.model_id for o in client.get_run(run_id).outputs.model_outputs] == [model_id]
    assert [(m.key, m.value, m.model_id) for m in metrics] == [("validation_mean", 480.0, model_id)]
    mlflow.set_tracking_uri(uri)
    info = mlflow.models.get_model_info(model_uri)
    flavors = info.flavors.keys() >= {"pytorch", "python_function"}
    assert (info.model_id, info.run_id, flavors) == (model_id, run_id, True)
    assert mlflow.pyfunc.load_model(model_uri).predict(np.zeros((5, 4), np.float32)).shape == (5, 2)


def test_models_logged_from_several_threads_at_once_all_log(store):
    """torch.export is not thread-safe: log_torch_model from threads (the load benchmark's
    replay plays several trials' writers in one process) exports one at a time."""
    from concurrent.futures import ThreadPoolExecutor

    from pgservice.tracking import artifacts

    uri, experiment_id = store
    client = mlflow.MlflowClient(uri)
    sizes = [(4, 16 + 8 * i, 2) for i in range(6)]  # six architectures: each one traced
    runs = [client.create_run(experiment_id).info.run_id for _ in sizes]
    with ThreadPoolExecutor(6) as pool:
        uris = list(pool.map(lambda a: artifacts.log_torch_model(uri, a[0], "actor", _mlp(0, a[1]), True)[0],
                             zip(runs, sizes)))
    assert len(set(uris)) == 6
    assert all(str(client.get_logged_model(u.removeprefix("models:/")).status) == "READY" for u in uris)


def test_the_warm_up_traces_the_architectures_to_come(store, monkeypatch):
    """WarmUp names the models' architectures (Trainer.architectures): the first real model
    of each is not traced again, and holds its own weights, not the warm-up's zeros."""
    from pgservice.engine.policy import export_mlp
    from pgservice.tracking import artifacts

    uri, experiment_id = store
    torch_internals._PROGRAMS.clear()
    artifacts.warm_up(True, [((4, 64, 2), True), ((4, 64, 1), False)])
    assert len(torch_internals._PROGRAMS) == 2
    real, traced = torch.export.export, []
    monkeypatch.setattr(torch.export, "export", lambda *a, **k: traced.append(1) or real(*a, **k))
    client = mlflow.MlflowClient(uri)
    mlflow.set_tracking_uri(uri)
    x = torch.as_tensor(np.random.default_rng(1).normal(size=(6, 4)).astype(np.float32))
    for seed, sizes, softmax in [(10, (4, 64, 2), True), (11, (4, 64, 1), False)]:
        tensors = _mlp(seed, sizes)
        model_uri = artifacts.log_torch_model(uri, client.create_run(experiment_id).info.run_id, "m", tensors,
                                              softmax)[0]
        with torch.no_grad():
            np.testing.assert_allclose(mlflow.pytorch.load_model(model_uri)(x).numpy(),
                                       export_mlp(tensors, softmax)(x).numpy(), rtol=1e-6, atol=1e-6)
    assert traced == []


def test_writer_answers_an_ask_without_being_waited_for(store):
    from pgservice.tracking.ops import CreateRun
    from pgservice.tracking.writer import TrackingWriter

    uri, _ = store
    writer = TrackingWriter(uri, retry_seconds=5)
    try:
        writer.send(CreateRun("set", "export-test", None, "asked", {}, {}))
        token = writer.ask()
        started = time.perf_counter()
        first = writer.answered(token)  # the writer is still importing MLflow: no answer yet, and no wait
        assert time.perf_counter() - started < 0.5 and first is None
        runs = writer.answered(token, wait=True, timeout=120)
        assert set(runs) == {"set"} and mlflow.MlflowClient(uri).get_run(runs["set"]).info.run_name == "asked"
        assert writer.answered(token) == runs  # answered once, kept
        later = writer.barrier(timeout=60)  # a barrier after it reads past the ask's answer
        assert later == runs and writer.experiments.get("export-test")
    finally:
        writer.close(timeout=60)
