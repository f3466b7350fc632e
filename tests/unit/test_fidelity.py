"""Issue 14's pieces without a run: the noisy log-probability, validation with exploration noise,
the plans of the lr study and the readings, the rate rule, Holm's correction, cell names."""

import numpy as np
import pytest
import torch

from pgservice.engine.config import VARIANTS, build_config
from pgservice.engine.losses import log_probs, noisy_log_probs
from pgservice.engine.policy import explore_probabilities, softmax_numpy
from pgservice.engine.rollout import play
from pgservice.engine.trainer import Trainer
from pgservice.errors import ConfigError
from pgservice.orchestration.ablation import load_ablation
from pgservice.pipeline import plan_from_data, write_plan
from pgservice.reporting.fidelity import holm
from pgservice.studies import (
    LR_ACTOR,
    LR_CRITIC,
    READINGS,
    base_rates,
    check_base,
    choose,
    choose_rates,
    design_of,
    lr_of,
    lr_study_plan,
    reading_of,
    readings_plan,
)
from tests.conftest import REPO


def test_noisy_log_prob_is_log_of_the_clipped_renormalised_weights():
    logits = torch.tensor([[0.3, -1.0, 0.5], [2.0, 0.0, -2.0]], dtype=torch.float64, requires_grad=True)
    noise = torch.tensor([[0.1, -0.5, 0.05], [-0.9, 0.2, 0.3]], dtype=torch.float64)
    actions = torch.tensor([0, 2])
    got = noisy_log_probs(logits, actions, noise)
    p = softmax_numpy(logits.detach().numpy())
    w = explore_probabilities(p, 1.0, noise.numpy())
    want = np.log(w[[0, 1], [0, 2]] / w.sum(-1))
    np.testing.assert_allclose(got.detach().numpy(), want, rtol=1e-12)
    got.sum().backward()  # the gradient reaches the logits through the softmax
    assert torch.isfinite(logits.grad).all() and logits.grad.abs().sum() > 0
    # no noise: the clean softmax's log-probability
    torch.testing.assert_close(noisy_log_probs(logits, actions, torch.zeros_like(noise)), log_probs(logits, actions))


def test_noisy_log_prob_where_every_weight_clips_is_the_clean_one():
    logits = torch.tensor([[0.0, 1.0]], dtype=torch.float64)
    noise = torch.tensor([[-5.0, -5.0]], dtype=torch.float64)
    torch.testing.assert_close(noisy_log_probs(logits, torch.tensor([1]), noise), log_probs(logits, torch.tensor([1])))


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Acrobot-v1"])
def test_recorded_noise_is_the_noise_the_actions_were_sampled_with(env_id):
    """Every recorded action has a positive weight under its step's recorded noise (an action
    whose weight clipped to 0 cannot be drawn), the noise scales with each repetition's sigma,
    and two actions take the general path only when the noise is recorded."""
    trainer = Trainer(build_config({"env": env_id, "repetitions": 2, "budget": 100}))
    dist, policy = trainer.dist, trainer.actor.numpy_policy()
    sigma = np.array([0.2, 0.4])
    env = trainer.pool.get(2 * 3)
    actor = dist.step_actor(policy, np.random.default_rng(1), (2, 3), "explore", sigma, record_noise=True)
    roll = play(env, actor, 2, 3, np.random.default_rng(2), distribution=dist)
    n = dist.n
    assert roll.noise is not None and roll.noise.shape == (*roll.actions.shape, n)
    mask = roll.mask
    ones = np.ones((*roll.obs.shape[:-1], 1), np.float32)
    x = np.concatenate([roll.obs, ones], -1)[:, :, :-1]  # [R, f, T, d+1]
    logits = np.stack([policy.logits(x[:, :, t]).copy() for t in range(x.shape[2])], 2)
    weights = explore_probabilities(softmax_numpy(logits.astype(np.float64)), 1.0, roll.noise.astype(np.float64))
    chosen = np.take_along_axis(weights, roll.actions[..., None], -1)[..., 0]
    assert (chosen[mask] > 0).all()
    s0, s1 = roll.noise[0][mask[0]].std(), roll.noise[1][mask[1]].std()
    assert 1.6 < s1 / s0 < 2.5
    clean = dist.step_actor(policy, np.random.default_rng(1), (2, 3), "explore", sigma)
    assert not getattr(clean, "records_noise", False)
    trainer.pool.close()


def test_noisy_log_prob_trains_and_is_refused_on_box_actions():
    cfg = build_config({"repetitions": 2, "budget": 100, "log_prob": "noisy", "validation_episodes": 10})
    res = Trainer(cfg).run()
    assert len(res) == 2 and all(r.train_episodes == 100 for r in res)
    with pytest.raises(ConfigError, match="log_prob: noisy is for Discrete actions"):
        Trainer(build_config({"env": "Pendulum-v1", "algo": "actor-critic", "log_prob": "noisy"}))


def test_validation_with_exploration_noise_changes_only_the_validation():
    base = {"repetitions": 2, "budget": 400, "criterion": 30.0, "validation_threshold": 30.0,
            "validation_episodes": 50, "seed": 3}
    sample = Trainer(build_config(base)).run()
    explore = Trainer(build_config({**base, "validation_policy": "explore"})).run()
    assert [r.criterion_episodes for r in sample] == [r.criterion_episodes for r in explore]
    assert any(r.validations for r in sample)
    assert [r.validations[:1] for r in sample] != [r.validations[:1] for r in explore]


def test_lr_study_plan_has_26_cells_and_reinforce_has_no_critic_rate():
    base = load_ablation(REPO / "tune_configs" / "ablation.yaml")
    data = lr_study_plan(base)
    assert len(data["variants"]) == 3 * len(LR_ACTOR) * len(LR_CRITIC) + len(LR_ACTOR) == 26
    assert "reinforce.lra0.001" in data["variants"] and "ac-full.lra0.003.lrc0.03" in data["variants"]
    assert all("lr_critic" not in v for n, v in data["variants"].items() if n.startswith("reinforce"))
    assert {lr_of(n) for n in data["variants"]} >= {("ac-full", 0.003, 0.03), ("reinforce", 0.001, None)}
    assert design_of(list(data["variants"])) == "lr"


def test_readings_plan_fixes_each_reading(tmp_path):
    base = load_ablation(REPO / "tune_configs" / "ablation.yaml")
    rates = {"actor-critic": {"lr_actor": 0.003, "lr_critic": 0.03}, "reinforce": {"lr_actor": 0.003}}
    plan = write_plan(readings_plan(base, rates), tmp_path / "plan.yaml")
    assert len(plan.variants) == len(READINGS) * 4
    a, b, c = (plan.config(f"{r}.ac-full") for r in "abc")
    assert (a.lr_actor, a.lr_critic, a.log_prob, a.truncation, a.validation_policy) == (
        1e-3, 1e-3, "clean", "bootstrap", "sample")
    assert (b.lr_actor, b.lr_critic) == (0.003, 0.03) and b.log_prob == "clean"
    assert (c.lr_actor, c.lr_critic, c.log_prob, c.truncation, c.validation_policy) == (
        1e-3, 1e-3, "noisy", "cut", "explore")
    assert plan.config("c.reinforce").sigma == 0.6571 and plan.config("b.reinforce").sigma == 0.0671
    assert plan.config("b.reinforce").lr_actor == 0.003
    assert plan.config("greedy.ac-full").validation_policy == "greedy"
    assert design_of(list(plan.variants)) == "readings" and reading_of("c.ac-bootstrap") == ("c", "ac-bootstrap")
    assert base_rates(base)["actor-critic"] == {"lr_actor": base.config("ac-full").lr_actor,
                                                "lr_critic": base.config("ac-full").lr_critic}


def test_rate_rule_prefers_fully_validated_then_fewest_episodes_then_smaller_rates():
    cell = lambda a, c, v, e: {"lr_actor": a, "lr_critic": c, "validated": v, "repetitions": 20, "episodes_mean": e}  # noqa: E731
    cells = [cell(1e-3, 1e-2, 20, 3000), cell(3e-3, 3e-2, 19, 2000), cell(3e-3, 1e-2, 20, 2900),
             cell(1e-3, 3e-2, 20, 2900)]
    assert choose(cells) == cells[3]  # 20/20 beats fewer episodes at 19/20; the tie by the smaller lr_actor
    assert choose([cell(1e-3, 1e-2, 18, 2000), cell(3e-3, 1e-2, 19, 5000)])["validated"] == 19
    assert choose([]) is None


def test_holm_matches_the_step_down_procedure():
    assert holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    assert holm([0.5, 0.001]) == pytest.approx([0.5, 0.002])
    assert holm([0.9, 0.8, 0.7]) == [1.0, 1.0, 1.0]  # 3 x 0.7 caps at 1; later ones cannot be lower
    assert holm([0.2, 0.01, 0.03, 0.04]) == pytest.approx([0.2, 0.04, 0.09, 0.09])


def test_names_that_are_not_cells_are_a_plain_ablation():
    assert design_of(list(VARIANTS)) is None
    assert design_of(["a.ac-full", "reinforce"]) is None
    assert lr_of("ac-full") is None and reading_of("zz.ac-full") is None


def test_a_cell_without_repetitions_is_never_chosen():
    cell = lambda a, v, r, e: {"lr_actor": a, "lr_critic": 0.01, "validated": v, "repetitions": r, "episodes_mean": e}  # noqa: E731
    assert choose([cell(1e-3, 19, 20, 900), cell(3e-3, 0, 0, None)])["lr_actor"] == 1e-3


def test_the_choice_names_the_grid_edge_it_sits_on():
    numbers, params = {}, {}
    for a, c, e in ((1e-3, 1e-2, 3000), (1e-3, 3e-2, 2000), (1e-3, 3e-3, 2500)):
        name = f"ac-full.lra{a:g}.lrc{c:g}"
        numbers[name] = {"validated": 20, "repetitions": 20, "criterion_episodes": {"mean": e}}
        params[name] = {"variant": "ac-full", "lr_actor": a, "lr_critic": c}
    rates = choose_rates(numbers, params)
    assert rates["actor-critic"] == {"lr_actor": 1e-3, "lr_critic": 3e-2}
    assert rates["on_grid_edge"] == {"ac-full lr_critic": "upper"}  # one lr_actor: no edge to be on


def test_fidelity_studies_need_the_reports_variants_on_cartpole(tmp_path):
    base = load_ablation(REPO / "tune_configs" / "ablation.yaml")
    check_base(base, "lr")
    renamed = tmp_path / "renamed.yaml"
    renamed.write_text("variants: {full: {algo: actor-critic}}\n")
    with pytest.raises(ConfigError, match="variants.full must be named by what it is"):
        check_base(load_ablation(renamed), "lr")
    mislabelled = tmp_path / "mislabelled.yaml"
    mislabelled.write_text("variants: {ac-full: {algo: actor-critic, bootstrap: false}}\n")
    with pytest.raises(ConfigError, match="its config is ac-baseline"):
        check_base(load_ablation(mislabelled), "readings")
    elsewhere = tmp_path / "acrobot.yaml"
    elsewhere.write_text("fixed: {env: Acrobot-v1}\nvariants: {ac-full: {algo: actor-critic}}\n")
    with pytest.raises(ConfigError, match="trains on Acrobot-v1"):
        check_base(load_ablation(elsewhere), "fidelity")


def test_a_cell_name_too_long_is_refused_before_anything_is_written(tmp_path):
    data = {"repetitions": 2, "fixed": {}, "variants": {"ac-full." + "x" * 60: {"algo": "actor-critic"}}}
    with pytest.raises(ConfigError, match="at most 64 characters; it has 68"):
        write_plan(data, tmp_path / "sub" / "plan.yaml")
    assert not (tmp_path / "sub").exists()
    assert plan_from_data({**data, "variants": {"ac-full": {"algo": "actor-critic"}}}, "x").variants


def test_only_the_reports_variant_names_make_a_design():
    assert design_of(["a.small", "b.large"]) is None and design_of(["c.sigma-0.03"]) is None
    assert lr_of("custom.lra0.001") is None
