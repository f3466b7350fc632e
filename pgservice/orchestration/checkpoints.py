"""Trial checkpoints: what a trial saves at an update boundary, loaded safely, checked before a resume.

A checkpoint is one file, `trial.pt`, in the directory Tune keeps for the checkpoint:
{"trainer": Trainer.state_dict(), "runs": the MLflow run ids by key, "episodes",
"restores", "outage_seconds"}. It is loaded with weights_only=True: a checkpoint that
would run code when unpickled is refused.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from pgservice.errors import ConfigError, one_line

CHECKPOINT_FILE = "trial.pt"


@contextmanager
def checkpoint_directory(state: dict[str, Any]) -> Iterator[Path]:
    """A temporary directory holding the state as trial.pt (Tune copies it), removed after."""
    import torch

    d = Path(tempfile.mkdtemp(prefix="pgservice-ckpt-"))
    try:
        torch.save(state, d / CHECKPOINT_FILE)
        yield d
    finally:
        shutil.rmtree(d, ignore_errors=True)


def load_trial_state(path: Path) -> dict[str, Any]:
    """A trial checkpoint, loaded with weights_only=True (no arbitrary unpickling)."""
    import torch

    try:
        return torch.load(path, weights_only=True)
    except Exception as err:  # noqa: BLE001 - any failure means the checkpoint is unusable
        raise ConfigError(f"checkpoint {path} is corrupt or unreadable ({type(err).__name__})") from None


def check_checkpoints(tuner) -> None:
    """Before resuming: every checkpoint a trial will restore from must load (weights_only)."""
    try:
        results = list(tuner.get_results())
    except Exception as err:  # noqa: BLE001 - Tune could not read its own experiment state
        raise ConfigError(f"--resume: Tune's trial states cannot be restored ({one_line(err, 200)})") from None
    for res in results:
        if (res.metrics or {}).get("complete") or res.checkpoint is None:
            continue
        path = Path(res.checkpoint.path) / CHECKPOINT_FILE
        if not path.is_file():
            raise ConfigError(f"--resume: checkpoint {path} is missing")
        state = load_trial_state(path)
        if not isinstance(state, dict) or not {"trainer", "runs"} <= set(state):
            raise ConfigError(f"--resume: checkpoint {path} is not a pgservice trial checkpoint")
