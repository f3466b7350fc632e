"""SweepSpec, the typed carrier of a study: checked once, its parsed space saved with the sweep,
a trial's config from the spec alone, and a sweep saved by the previous pgservice (which kept
only the space file's path) resumed or refused in one line."""

from __future__ import annotations

import contextlib
import io
import json
import pickle
import sys
from pathlib import Path

import pytest

from pgservice.errors import ConfigError
from pgservice.orchestration.ablation import load_ablation
from pgservice.orchestration.space import load_space, point_to_config
from pgservice.orchestration.spec import SWEEP_FILE, SweepSpec
from tests.conftest import REPO

# (1e-1 is text to YAML: a string value, kept as it is through the saved spec)
SPACE = ("algo: reinforce\nfixed: {budget: 500, hidden: [16]}\nspace: {sigma: {grid: [0.03, 0.0449, 1e-1]}, "
         "hidden: {grid: [[8], [16, 16]]}, gamma: {uniform: [0.99, 1.0]}}\n")
PLAN = "repetitions: 3\nfixed: {budget: 500}\nvariants: {reinforce: {algo: reinforce}, ac: {algo: actor-critic}}\n"
POINTS = [{"sigma": s, "hidden": h, "gamma": g} for s in (0.03, 0.0449, "1e-1") for h in ([8], [16, 16])
          for g in (0.99, 0.995123456789)]


def _old_form(space_file: Path, storage: Path, **changes) -> dict:
    """pgservice_sweep.json as the pgservice before this one wrote it: asdict of a SweepSpec
    that kept the space file's path and no space."""
    return {"name": "old", "algo": "reinforce", "space_file": str(space_file), "search": "random", "num_samples": 4,
            "seed": 7, "repetitions": 2, "overrides": {"validation_episodes": 5}, "tracking_uri": "sqlite:////x/m.db",
            "experiment": "pgservice-tune-reinforce", "sweep_run_id": "0" * 32, "storage": str(storage),
            "checkpoint_seconds": 20.0, "log_models": True, "max_failures": 2, "max_concurrent": None,
            "tracking_retry_seconds": 300.0, "command": "pgservice tune --algo reinforce", "fault": None,
            "study": "sweep", "scheduler": "none", "report_episodes": 100, "max_budget": 500,
            "grace_episodes": None, "reduction_factor": None, "min_samples": None, **changes}


def _save_old(tmp_path: Path, **changes) -> tuple[Path, Path]:
    space_file, storage = tmp_path / "space.yaml", tmp_path / "tune_results"
    space_file.write_text(PLAN if changes.get("study") == "ablation" else SPACE)
    (storage / "old").mkdir(parents=True)
    (storage / "old" / SWEEP_FILE).write_text(json.dumps(_old_form(space_file, storage, **changes), indent=2))
    return space_file, storage


def test_a_sweep_saved_by_the_previous_pgservice_resumes_with_the_configs_it_had(tmp_path):
    space_file, storage = _save_old(tmp_path)
    spec = SweepSpec.load(storage, "old", checkpoint_seconds=2.0)
    assert spec.space == load_space(space_file, "reinforce")
    assert spec.checkpoint_seconds == 2.0 and spec.seed == 7 and spec.repetitions == 2
    old = load_space(space_file, "reinforce")  # what the previous trial read at every attempt
    for point in POINTS:
        assert spec.config_for(point) == point_to_config(old, point, {"validation_episodes": 5, "repetitions": 2,
                                                                      "seed": 7})
    spec.save()  # a resume saves the spec again: the new form, its space in it
    space_file.unlink()
    again = SweepSpec.load(storage, "old")
    assert again.space == spec.space and [again.config_for(p) for p in POINTS] == [spec.config_for(p) for p in POINTS]


def test_an_ablation_saved_by_the_previous_pgservice_resumes(tmp_path):
    space_file, storage = _save_old(tmp_path, study="ablation", algo="ablation")
    spec = SweepSpec.load(storage, "old")
    assert spec.is_ablation and spec.space == load_ablation(space_file)
    assert spec.config_for({"variant": "ac"}) == load_ablation(space_file).config("ac", spec.trial_overrides())


def test_a_sweep_of_the_older_form_with_kind_and_extra_resumes(tmp_path):
    space_file, storage = _save_old(tmp_path, kind="sweep", extra={"fault": "raise:3"})
    data = json.loads((storage / "old" / SWEEP_FILE).read_text())
    del data["study"], data["fault"]
    (storage / "old" / SWEEP_FILE).write_text(json.dumps(data))
    spec = SweepSpec.load(storage, "old")
    assert spec.study == "sweep" and spec.fault == "raise:3" and spec.space == load_space(space_file, "reinforce")


@pytest.mark.parametrize("damage,why", [(lambda f: f.unlink(), "cannot read"),
                                        (lambda f: f.write_text("algo: reinforce\nspace: {}\n"), "empty")])
def test_a_previous_sweep_whose_space_file_no_longer_loads_is_refused_in_one_line(tmp_path, damage, why,
                                                                                   monkeypatch):
    space_file, storage = _save_old(tmp_path)
    damage(space_file)
    with pytest.raises(ConfigError) as err:
        SweepSpec.load(storage, "old")
    message = str(err.value)
    assert "earlier pgservice" in message and str(space_file) in message and why in message
    # and through the command: one line, exit 2, before anything else is looked at
    from pgservice.cli import main

    monkeypatch.setattr(sys, "argv", ["pgservice", "tune", "--resume", "old", "--storage", str(storage),
                                      "--no-progress"])
    stderr = io.StringIO()
    with contextlib.redirect_stderr(stderr), pytest.raises(SystemExit) as exit_:
        main()
    assert exit_.value.code == 2
    lines = stderr.getvalue().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pgservice tune: error: --resume: ") and why in lines[0], lines


def _created(tmp_path: Path, text: str = SPACE) -> SweepSpec:
    (tmp_path / "space.yaml").write_text(text)
    space = load_ablation(tmp_path / "space.yaml") if "variants" in text else load_space(tmp_path / "space.yaml")
    return SweepSpec.create(space, overrides={"validation_episodes": 5}, at_once=1, name="new", experiment="e",
                            storage=tmp_path / "tune_results", tracking_uri=f"sqlite:///{tmp_path / 'm.db'}",
                            repetitions=2, seed=3)


@pytest.mark.parametrize("text", [SPACE, PLAN], ids=["sweep", "ablation"])
def test_the_saved_spec_holds_its_space_and_gives_the_same_configs_without_the_file(tmp_path, text):
    spec = _created(tmp_path, text)
    points = [{"variant": v} for v in spec.space.variants] if spec.is_ablation else POINTS
    configs = [spec.config_for(p) for p in points]
    spec.directory.mkdir(parents=True)
    spec.save()
    (tmp_path / "space.yaml").unlink()  # neither a resume nor a trial reads it
    loaded = SweepSpec.load(tmp_path / "tune_results", "new")
    assert loaded == spec and [loaded.config_for(p) for p in points] == configs
    shipped = pickle.loads(pickle.dumps(spec))  # as Tune hands it to each trial
    assert shipped == spec and [shipped.config_for(p) for p in points] == configs
    assert spec.space_file == str((tmp_path / "space.yaml").resolve())


def test_check_refuses_a_bad_setting_in_one_line():
    space = load_space(REPO / "tune_configs" / "reinforce.yaml")
    with pytest.raises(ConfigError, match=r"^--num-samples: must be at least 1 \(got 0\)$"):
        SweepSpec.check(space, overrides={}, at_once=1, name="n", num_samples=0)
    with pytest.raises(ConfigError, match="^--name: '../x' is not a sweep name"):
        SweepSpec.check(space, overrides={}, at_once=1, name="../x")
    with pytest.raises(ConfigError, match="^--grace-episodes: only with --scheduler"):
        SweepSpec.check(space, overrides={}, at_once=1, name="n", grace_episodes=5)


def test_tune_has_a_flag_for_every_spec_field_with_a_help_text():
    """A field of SweepSpec with a help text is a `tune` flag, with that text."""
    import inspect
    from dataclasses import fields

    from pgservice.cli import app

    command = next(c for c in app.registered_commands if c.callback.__name__ == "tune")
    options = {name: p.default for name, p in inspect.signature(command.callback).parameters.items()}
    for f in fields(SweepSpec):
        if "help" in f.metadata:
            assert options[f.name].help == f.metadata["help"], f.name
        else:
            assert f.name not in options or f.name == "space", f.name
