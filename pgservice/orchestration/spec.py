"""A study's settings and search space, typed: everything a trial needs besides its sampled point.

SweepSpec carries a sweep's (or an ablation's) hyperparameter set from the command line to
the trial. `SweepSpec.create` checks every setting before anything runs (bad input: one
ConfigError line) and holds the parsed space (a SearchSpace; an ablation's AblationPlan),
so a trial's TrainConfig is `config_for(point)`, computed from the spec alone: no file is
read. Tune hands each trial the spec itself (orchestration/sweep.py). `pgservice_sweep.json`
in the sweep's directory under `--storage` holds the spec, its space included, so `--resume`
and remote Ray workers never need the space file (`space_file` keeps its path, a record).

A field with a help text in its metadata is also a `pgservice tune` flag (cli/tune.py,
config_flags.with_spec_flags): a field added here with one gets its flag.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from pgservice.engine.config import TrainConfig
from pgservice.errors import ConfigError, one_line
from pgservice.orchestration.ablation import AblationPlan, check_plan_resources, load_ablation
from pgservice.orchestration.schedulers import check_scheduler, largest_budget, scheduler_fields
from pgservice.orchestration.search import check_search
from pgservice.orchestration.space import Dimension, SearchSpace, check_space_resources, load_space, point_to_config
from pgservice.tracking.retry import RETRY_SECONDS
from pgservice.tracking.schema import Kind
from pgservice.tracking.store import resolve_tracking_uri

SWEEP_FILE = "pgservice_sweep.json"
SWEEP_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
# Trial-side settings: given again with --resume, they apply to the resumed trials (the
# others are the sweep's own; --max-failures is Tune's, fixed when the sweep started).
TRIAL_SETTINGS = ("checkpoint_seconds", "tracking_retry_seconds")
SCHEDULER_OPTIONS = ("grace_episodes", "reduction_factor", "min_samples")


def sweep_name(name: str, flag: str = "--name") -> str:
    """A sweep's or ablation's name (--name, --resume): one directory under --storage, so
    letters, digits, '.', '_' and '-'; never '..', '/', an absolute path or empty."""
    if not name:
        raise ConfigError(f"{flag}: must not be empty")
    if not SWEEP_NAME.fullmatch(name):
        raise ConfigError(f"{flag}: {name!r} is not a sweep name: use letters, digits, '.', '_' and '-' "
                          "(at most 128, not starting with '.' or '-'); it is a directory under --storage")
    return name


def flag(default: Any = MISSING, *, help: str, low: int | None = None, envvar: str | None = None,
         kept: bool = False, flag_type: type | None = None) -> Any:
    """A field that is also a `tune` flag: its help text; low, the smallest value it takes
    (checked by check_settings); envvar, where the flag's value may come from; kept, the flag
    defaults to unset, not to the field's default (a resumed sweep keeps its own value);
    flag_type, the flag's type where it is not the field's (a path kept as text)."""
    return field(default=default, metadata={"help": help, "low": low, "envvar": envvar, "kept": kept,
                                            "flag_type": flag_type})


@dataclass(kw_only=True)
class SweepSpec:
    algo: str = flag(help="reinforce or actor-critic (with --resume: the sweep's)")
    search: str = flag("random", help="random (the report's grids) or optuna (TPE)")
    num_samples: int = flag(10, help="hyperparameter sets to try", low=1)
    repetitions: int = flag(5, help="repetitions per set", low=1)
    seed: int = flag(0, help="seeds the search and the repetitions (seed .. seed+repetitions-1)")
    max_concurrent: int | None = flag(None, help="trials at once [cluster CPUs]", low=1)
    name: str = flag(help="sweep name (Tune's experiment dir) [<algo>-<search>-<time>]")
    experiment: str = flag(help="MLflow experiment [pgservice-tune-<algo>]")
    tracking_uri: str = flag(help="MLflow tracking URI [sqlite under ./mlruns]", envvar="MLFLOW_TRACKING_URI")
    storage: str = flag(help="where Tune keeps its state [./tune_results]", envvar="PGSERVICE_STORAGE",
                        flag_type=Path)
    checkpoint_seconds: float = flag(20.0, help="trial checkpoint period [20; --resume: the sweep's]", low=0,
                                     kept=True)
    max_failures: int = flag(2, help="retries of a failed trial from its checkpoint", low=0)
    tracking_retry_seconds: float = flag(
        RETRY_SECONDS, low=0, kept=True, envvar="PGSERVICE_TRACKING_RETRY_SECONDS",
        help="how long a trial keeps retrying writes while the MLflow server is down before it fails "
             "[300; --resume: the sweep's]")
    log_models: bool = flag(True, help="log actor/critic models")
    # Early stopping (orchestration/schedulers.py): Tune's scheduler and its options, the
    # intermediate results' cadence, and the largest budget of a trial (the schedulers' max_t).
    scheduler: str = flag("none", kept=True, help="stop hopeless trials early: none, asha, median or hyperband "
                                                  "(Ray Tune's) [none; --resume: the sweep's]")
    grace_episodes: int | None = flag(None, help="episodes before a trial can be stopped [30% of the budget]")
    reduction_factor: float | None = flag(None, help="asha, hyperband: [3]")
    min_samples: int | None = flag(None, help="median: other trials needed to compare against [3]")
    report_episodes: int = flag(100, kept=True, help="a trial reports its progress every this many episodes [100]")
    max_budget: int = 0
    # What the trials train: the parsed space (an ablation: its plan, one trial per variant),
    # the file it was read from (a record: nothing reads it again), and what the command
    # sets on top of every point.
    space: SearchSpace | AblationPlan
    space_file: str
    overrides: dict[str, Any]
    study: str = Kind.SWEEP  # or Kind.ABLATION: space is an AblationPlan
    sweep_run_id: str = ""  # the study's parent run, created by orchestration/sweep.py:open_study
    command: str = ""
    fault: str | None = None  # PGSERVICE_FAULT for the reliability tests (orchestration/fault_injection.py)

    @property
    def is_ablation(self) -> bool:
        return self.study == Kind.ABLATION

    def config_for(self, point: dict[str, Any]) -> TrainConfig:
        """The TrainConfig of the trial at point (a sampled point; an ablation's {"variant": name})."""
        if self.is_ablation:
            return self.space.config(point["variant"], self.trial_overrides())
        return point_to_config(self.space, point, self.trial_overrides())

    def param_names(self) -> list[str]:
        if self.is_ablation:
            return ["variant"]
        return [d.name for d in self.space.dimensions]

    def described(self) -> dict[str, Any]:
        """What the study tries: the space's distributions, or the ablation's variants."""
        return self.space.variants if self.is_ablation else self.space.describe()

    def trial_overrides(self) -> dict[str, Any]:
        return {**self.overrides, "repetitions": self.repetitions, "seed": self.seed}

    @property
    def directory(self) -> Path:
        return Path(self.storage, self.name)

    @classmethod
    def check(cls, space: SearchSpace | AblationPlan, *, overrides: dict[str, Any], at_once: int | None,
              confirm: int = 0, **settings: Any) -> dict[str, Any]:
        """The field values of a new study over space, every setting checked before anything
        runs (bad input: ConfigError, one line); settings: SweepSpec's fields, None or left out
        for the field's default.

        Checked: each setting (check_settings), the name; for a sweep, the space's first point
        and every env it names, its largest trial (`at_once` side by side on this machine;
        None: on a cluster, envs only) and, with confirm N, the winner retrained on N fresh
        seeds fit this machine, and the scheduler's options against the largest budget; for an
        ablation, every variant's env and trainer."""
        from pgservice.engine.envs import check_env  # gymnasium: only where a study is checked

        given = {k: v for k, v in settings.items() if v is not None}
        check_settings(given)
        values = {**{f.name: f.default for f in fields(cls) if f.default is not MISSING}, **given}
        sweep_name(values["name"])
        trial = {**overrides, "repetitions": values["repetitions"], "seed": values["seed"]}
        if isinstance(space, AblationPlan):
            check_plan_resources(space, trial, at_once)
            return {**values, "algo": "ablation", "search": "random", "num_samples": 1, "study": Kind.ABLATION}
        first = point_to_config(space, space.first_point(), trial)
        check_env(first)
        check_space_resources(space, trial, at_once, confirm)
        early = scheduler_fields(values["scheduler"], largest_budget(space, first, overrides),
                                 given.get("report_episodes"), **{k: given.get(k) for k in SCHEDULER_OPTIONS})
        return {**values, **early, "algo": space.algo, "study": Kind.SWEEP}

    @classmethod
    def create(cls, space: SearchSpace | AblationPlan, *, overrides: dict[str, Any], at_once: int | None,
               confirm: int = 0, tracking_uri: str | None = None, **settings: Any) -> SweepSpec:
        """A new study's spec (check), its tracking URI resolved once the checks passed (the
        embedded store's directory is made only then) and its space file (space.source) kept
        as an absolute path."""
        values = cls.check(space, overrides=overrides, at_once=at_once, confirm=confirm, **settings)
        values["storage"] = str(values["storage"])
        return cls(**values, space=space, space_file=str(Path(space.source).resolve()), overrides=dict(overrides),
                   tracking_uri=resolve_tracking_uri(tracking_uri))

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
        have been moved), with trial-side settings (TRIAL_SETTINGS) given again on the command line."""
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
            study = data.get("study", Kind.SWEEP)
            if "space" in data:
                data["space"] = _space_from_saved(data["space"], study)
            else:
                data["space"] = _space_from_file(data, path)
            return cls(**{**data, "storage": str(storage), **given})
        except ConfigError:
            raise
        except (ValueError, TypeError, KeyError, AttributeError) as err:
            raise ConfigError(f"--resume: {path} is corrupt ({type(err).__name__})") from None


def check_settings(given: dict[str, Any]) -> None:
    """Settings given for a study (SweepSpec's fields; None: not given) in range: the search and
    the scheduler named, and each bounded field at least its `low`."""
    if given.get("search") is not None:
        check_search(given["search"])
    if given.get("scheduler") is not None:
        check_scheduler(given["scheduler"])
    for f in fields(SweepSpec):
        low, value = f.metadata.get("low"), given.get(f.name)
        if low is not None and value is not None and not value >= low:
            raise ConfigError(f"--{f.name.replace('_', '-')}: must be {'at least 1' if low else '>= 0'} (got {value})")


def _space_from_saved(saved: dict[str, Any], study: str) -> SearchSpace | AblationPlan:
    """The space as SweepSpec.save wrote it (dataclasses as mappings, tuples as lists)."""
    if study == Kind.ABLATION:
        return AblationPlan(**saved)
    dims = [Dimension(d["name"], d["distribution"], tuple(d["values"])) for d in saved.pop("dimensions")]
    return SearchSpace(**saved, dimensions=dims)


def _space_from_file(data: dict[str, Any], path: Path) -> SearchSpace | AblationPlan:
    """A spec saved before SweepSpec held its space names only the space file, which that
    pgservice read again at every trial: read it now, once, or refuse the resume."""
    file = Path(data["space_file"])
    try:
        if data.get("study", Kind.SWEEP) == Kind.ABLATION:
            return load_ablation(file)
        return load_space(file, data["algo"])
    except ConfigError as err:
        raise ConfigError(f"--resume: {path} was saved by an earlier pgservice, which kept only the path of the "
                          f"sweep's space file, and that file no longer loads ({one_line(err)})") from None
