"""Trial checkpoints are loaded with torch.load(weights_only=True): a checkpoint that would
run code when unpickled is refused, and nothing it carries runs."""

from pathlib import Path

import pytest
import torch

from pgservice.errors import ConfigError
from pgservice.orchestration.checkpoints import load_trial_state


class _Payload:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_checkpoint_that_runs_code_is_refused(tmp_path):
    marker = tmp_path / "ran"
    path = tmp_path / "trial.pt"
    torch.save({"trainer": _Payload(marker), "runs": {}}, path)
    with pytest.raises(ConfigError, match="corrupt or unreadable"):
        load_trial_state(path)
    assert not marker.exists()


def test_plain_checkpoint_loads(tmp_path):
    path = tmp_path / "trial.pt"
    torch.save({"trainer": {"w": torch.ones(2)}, "runs": {"set": "abc"}}, path)
    state = load_trial_state(path)
    assert state["runs"] == {"set": "abc"} and torch.equal(state["trainer"]["w"], torch.ones(2))
