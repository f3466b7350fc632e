"""A sweep's settings: everything a trial needs besides its sampled point, saved beside Tune's state.

`pgservice_sweep.json` in the sweep's directory under `--storage` holds a SweepSpec; a
`--resume` reads it back. A study is a sweep (a search over a space file) or an ablation
(one trial per variant of an ablation plan).
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from pgservice.engine.config import ConfigError, TrainConfig
from pgservice.orchestration.ablation import AblationPlan, load_ablation
from pgservice.orchestration.space import SearchSpace, load_space, point_to_config
from pgservice.tracking.retry import RETRY_SECONDS
from pgservice.tracking.schema import Kind

SWEEP_FILE = "pgservice_sweep.json"
SWEEP_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")


def sweep_name(name: str, flag: str = "--name") -> str:
    """A sweep's or ablation's name (--name, --resume): one directory under --storage, so
    letters, digits, '.', '_' and '-'; never '..', '/', an absolute path or empty."""
    if not name:
        raise ConfigError(f"{flag}: must not be empty")
    if not SWEEP_NAME.fullmatch(name):
        raise ConfigError(f"{flag}: {name!r} is not a sweep name: use letters, digits, '.', '_' and '-' "
                          "(at most 128, not starting with '.' or '-'); it is a directory under --storage")
    return name


@dataclass
class SweepSpec:
    name: str
    algo: str
    space_file: str
    search: str
    num_samples: int
    seed: int
    repetitions: int
    overrides: dict[str, Any]
    tracking_uri: str
    experiment: str
    sweep_run_id: str
    storage: str
    checkpoint_seconds: float = 20.0
    log_models: bool = True
    max_failures: int = 2
    max_concurrent: int | None = None
    tracking_retry_seconds: float = RETRY_SECONDS
    command: str = ""
    fault: str | None = None  # PGSERVICE_FAULT for the reliability tests (orchestration/fault_injection.py)
    study: str = Kind.SWEEP  # or Kind.ABLATION: space_file is an ablation plan, one trial per variant
    # Early stopping (orchestration/schedulers.py): Tune's scheduler and its options, the
    # intermediate results' cadence, and the largest budget of a trial (the schedulers' max_t).
    scheduler: str = "none"
    report_episodes: int = 100
    max_budget: int = 0
    grace_episodes: int | None = None
    reduction_factor: float | None = None
    min_samples: int | None = None

    @property
    def is_ablation(self) -> bool:
        return self.study == Kind.ABLATION

    def space(self) -> SearchSpace:
        return load_space(Path(self.space_file), self.algo)

    def plan(self) -> AblationPlan:
        return load_ablation(Path(self.space_file))

    def config_for(self, point: dict[str, Any]) -> TrainConfig:
        if self.is_ablation:
            return self.plan().config(point["variant"], self.trial_overrides())
        return point_to_config(self.space(), point, self.trial_overrides())

    def param_names(self) -> list[str]:
        if self.is_ablation:
            return ["variant"]
        return [d.name for d in self.space().dimensions]

    def trial_overrides(self) -> dict[str, Any]:
        return {**self.overrides, "repetitions": self.repetitions, "seed": self.seed}

    @property
    def directory(self) -> Path:
        return Path(self.storage, self.name)

    def save(self) -> None:
        """pgservice_sweep.json, replaced atomically (a resume reads it back), unless unchanged."""
        path = self.directory / SWEEP_FILE
        text = json.dumps(asdict(self), indent=2)
        if path.exists() and path.read_text() == text:
            return
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(text)
        os.replace(tmp, path)

    @classmethod
    def load(cls, storage: Path, name: str, **given: Any) -> SweepSpec:
        """The spec of the sweep `name` in storage, found where it is now (a sweep directory may
        have been moved), with trial-side settings given again on the command line."""
        sweep_name(name, "--resume")
        path = storage / name / SWEEP_FILE
        if not path.exists():
            raise ConfigError(f"--resume: no sweep named {name!r} in {storage}")
        try:
            data = json.loads(path.read_text())
            if not isinstance(data, dict):
                raise TypeError("not an object")
            # Written before 2026-12-15: `kind` for the study, the fault in `extra`.
            if "kind" in data:
                data["study"] = data.pop("kind")
            if "extra" in data:
                data["fault"] = (data.pop("extra") or {}).get("fault")
            known = {f.name for f in fields(cls)}
            unknown = sorted(set(data) - known)
            if unknown:
                raise TypeError(f"unknown field {unknown[0]!r}")
            return cls(**{**data, "storage": str(storage), **given})
        except (ValueError, TypeError) as err:
            raise ConfigError(f"--resume: {path} is corrupt ({type(err).__name__})") from None
