"""Per-env presets: CartPole's is the report's study; a preset fills what a config leaves out;
a preset file is also a `train --config` file."""

from pathlib import Path

import yaml

from pgservice.engine.config import build_config
from pgservice.engine.config_files import train_values_from_file

ROOT = Path(__file__).resolve().parents[2] / "tune_configs"


def test_cartpole_preset_is_the_report_study():
    """CartPole-v1's preset holds the report's protocol and exactly the spaces and selected sets
    of tune_configs/reinforce.yaml and actor_critic.yaml (and SELECTED_SETS)."""
    from pgservice.engine.config import SELECTED_SETS

    root = ROOT
    preset = yaml.safe_load((root / "envs" / "CartPole-v1.yaml").read_text())
    assert preset["fixed"]["criterion"] == 485.0 and preset["fixed"]["validation_threshold"] == 475.0
    for algo, name in (("reinforce", "reinforce.yaml"), ("actor-critic", "actor_critic.yaml")):
        space_file = yaml.safe_load((root / name).read_text())
        assert preset[algo]["space"] == space_file["space"]
        assert preset[algo]["selected"] == space_file["selected"] == SELECTED_SETS[algo]
        fixed = {**preset["fixed"], **preset[algo].get("fixed", {})}
        assert all(fixed[k] == v for k, v in space_file["fixed"].items() if k != "env")
    cfg = build_config({})
    assert (cfg.criterion, cfg.validation_threshold, cfg.hidden, cfg.budget) == (485.0, 475.0, (64,), 10_000)


def test_preset_fills_only_what_is_left_out():
    preset = yaml.safe_load((ROOT / "envs" / "Acrobot-v1.yaml").read_text())
    cfg = build_config({"env": "Acrobot-v1", "algo": "actor-critic", "gamma": 0.9})
    assert cfg.gamma == 0.9  # given: kept
    for key, value in preset["actor-critic"]["selected"].items():
        if key != "gamma":
            assert getattr(cfg, key) == value, key
    assert cfg.criterion == cfg.validation_threshold == -100.0
    # an env without a preset: Gymnasium's reward_threshold, criterion = threshold, the report's set
    other = build_config({"env": "MountainCar-v0"})
    assert other.validation_threshold == other.criterion == -110.0
    assert other.sigma == 0.0671


def test_a_preset_is_a_train_config_file():
    values = train_values_from_file(ROOT / "envs" / "Pendulum-v1.yaml", "actor-critic")
    cfg = build_config(values)
    assert cfg.env == "Pendulum-v1" and cfg.action_std == "learned" and cfg.update_every == 1
    assert build_config(train_values_from_file(ROOT / "envs" / "Pendulum-v1.yaml")).algo == "reinforce"
