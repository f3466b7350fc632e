"""The train -> validate -> retrain state machine, driven transition by transition."""

import pytest

from pgservice.engine.lifecycle import Decision, Lifecycle, Protocol, State

P = Protocol(budget=1000, criterion=485, window=100, threshold=475, max_attempts=4)


def trained(life, returns, times):
    out = None
    for _ in range(times):
        out = life.after_update([returns] * 10)
    return out


def test_needs_a_full_window_before_validating():
    life = Lifecycle(P)
    assert trained(life, 500.0, 9) is Decision.TRAIN  # 90 episodes only
    assert life.after_update([500.0] * 10) is Decision.VALIDATE
    assert life.state is State.VALIDATING
    assert life.criterion_episodes == 100


def test_criterion_is_on_the_last_100_mean():
    life = Lifecycle(P)
    trained(life, 100.0, 10)
    assert trained(life, 500.0, 6) is Decision.TRAIN  # mean of last 100: (40*100+60*500)/100 = 340
    assert trained(life, 500.0, 4) is Decision.VALIDATE


def test_solved_on_passing_validation():
    life = Lifecycle(P)
    trained(life, 490.0, 10)
    assert life.after_validation(480.0) is Decision.STOP
    assert life.state is State.SOLVED and life.reason is None
    assert life.validations == [480.0]


@pytest.mark.parametrize(
    "score,k", [(474.0, 10), (475.0 - 47.5, 19), (237.5, 55), (0.0, 100), (-50.0, 100), (470.0, 11)]
)
def test_retrain_length_k(score, k):
    assert P.retrain_episodes(score) == k


def test_retrain_length_k_rounds_halves_to_even_and_scales_by_a_negative_threshold():
    assert P.retrain_episodes(451.25) == 14  # round(14.5): Python's rounding, halves to even
    neg = Protocol(threshold=-100.0)
    assert neg.retrain_episodes(-110.0) == 19  # 10 + 90 * 10 / 100
    assert neg.retrain_episodes(-101.0) == 11
    assert neg.retrain_episodes(-500.0) == 100


def test_retraining_needs_k_episodes_and_criterion_again():
    life = Lifecycle(P)
    trained(life, 490.0, 10)
    assert life.after_validation(237.5) is Decision.TRAIN  # k = 55
    assert life.state is State.RETRAINING and life.retrain_required == 55
    assert trained(life, 490.0, 5) is Decision.TRAIN  # 50 < 55
    assert life.after_update([490.0] * 10) is Decision.VALIDATE  # 60 >= 55
    assert life.attempts == 1


def test_retraining_with_mean_below_criterion_keeps_training():
    life = Lifecycle(P)
    trained(life, 490.0, 10)
    life.after_validation(470.0)  # k = 11
    assert trained(life, 400.0, 3) is Decision.TRAIN


def test_four_failed_validations_fail():
    life = Lifecycle(P)
    trained(life, 490.0, 10)
    for _attempt in range(3):
        assert life.after_validation(400.0) is Decision.TRAIN
        assert trained(life, 490.0, 3) is Decision.VALIDATE
    assert life.after_validation(400.0) is Decision.STOP
    assert life.state is State.FAILED and life.reason == "validation"
    assert life.attempts == 4


def test_budget_spent_without_criterion_fails():
    life = Lifecycle(Protocol(budget=200))
    assert trained(life, 100.0, 19) is Decision.TRAIN
    assert life.after_update([100.0] * 10) is Decision.STOP
    assert (life.state, life.reason, life.episodes) == (State.FAILED, "budget", 200)


def test_criterion_on_the_last_budgeted_update_still_validates():
    life = Lifecycle(Protocol(budget=100))
    assert trained(life, 500.0, 10) is Decision.VALIDATE
    assert life.after_validation(100.0) is Decision.STOP  # no budget left to retrain
    assert life.reason == "budget"


def test_nan_fails_only_with_reason_nan():
    life = Lifecycle(P)
    assert life.after_update([10.0] * 10, finite=False) is Decision.STOP
    assert (life.state, life.reason) == (State.FAILED, "nan")
    other = Lifecycle(P)
    assert other.after_update([float("nan")] + [1.0] * 9) is Decision.STOP
    assert other.reason == "nan"


def test_nan_validation_score_fails():
    life = Lifecycle(P)
    trained(life, 490.0, 10)
    assert life.after_validation(float("nan")) is Decision.STOP
    assert life.reason == "nan"


def test_illegal_transitions_raise():
    life = Lifecycle(P)
    with pytest.raises(RuntimeError):
        life.after_validation(500.0)
    trained(life, 490.0, 10)
    with pytest.raises(RuntimeError):
        life.after_update([1.0])
    life.after_validation(490.0)
    with pytest.raises(RuntimeError):
        life.after_update([1.0])


def test_state_dict_round_trip():
    life = Lifecycle(P)
    trained(life, 490.0, 10)
    life.after_validation(300.0)
    trained(life, 480.0, 2)
    copy = Lifecycle.from_state_dict(P, life.state_dict())
    assert copy.state_dict() == life.state_dict()
    assert copy.after_update([480.0] * 10) == life.after_update([480.0] * 10)
