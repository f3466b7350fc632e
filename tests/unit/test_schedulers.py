"""Early stopping (orchestration/schedulers.py, mark_scheduler.py, progress.py): the options'
checks, the judged quantity on a real Trainer, and Tune's own schedulers behind MarkScheduler
(only mark results, each once; the state saved and restored onto new Trial objects)."""

from __future__ import annotations

import pytest

from pgservice.engine.config import build_config
from pgservice.engine.lifecycle import Lifecycle, State
from pgservice.engine.trainer import Trainer, protocol_of
from pgservice.errors import ConfigError
from pgservice.orchestration.progress import episodes_trained, progress, standing_rows
from pgservice.orchestration.schedulers import scheduler_fields


def test_defaults_follow_the_budget():
    assert scheduler_fields("none", 10_000) == {"scheduler": "none", "report_episodes": 100, "max_budget": 10_000}
    asha = scheduler_fields("asha", 10_000)
    assert (asha["grace_episodes"], asha["reduction_factor"]) == (3000, 3.0)
    assert scheduler_fields("median", 600, 20)["grace_episodes"] == 180
    assert scheduler_fields("median", 600, 20)["min_samples"] == 3
    assert "min_samples" not in scheduler_fields("hyperband", 600, 20)
    small = scheduler_fields("asha", 100)  # the smallest budget: the cadence follows the grace period
    assert (small["grace_episodes"], small["report_episodes"]) == (30, 30)


@pytest.mark.parametrize("name, report, given, needle", [
    ("sha", None, {}, "--scheduler"),
    ("none", None, {"grace_episodes": 100}, "--grace-episodes"),
    ("median", None, {"reduction_factor": 2.0}, "--reduction-factor"),
    ("asha", None, {"min_samples": 2}, "--min-samples"),
    ("asha", None, {"grace_episodes": 0}, "--grace-episodes"),
    ("asha", None, {"grace_episodes": 10_000}, "--grace-episodes"),
    ("asha", None, {"reduction_factor": 1.0}, "--reduction-factor"),
    ("hyperband", None, {"reduction_factor": float("inf")}, "--reduction-factor"),
    ("median", None, {"min_samples": 0}, "--min-samples"),
    ("asha", 0, {}, "--report-episodes"),
    ("asha", 500, {"grace_episodes": 200}, "--report-episodes"),
])
def test_out_of_range_options_are_refused_naming_the_flag(name, report, given, needle):
    with pytest.raises(ConfigError) as err:
        scheduler_fields(name, 10_000, report, **given)
    assert str(err.value).startswith(needle)


def _trainer() -> Trainer:
    config = build_config({"algo": "reinforce", "repetitions": 3, "budget": 400, "criterion": 60.0,
                           "criterion_window": 20, "validation_episodes": 20})
    return Trainer(config)


def test_progress_counts_validated_repetitions_at_the_criterion_and_caps_the_others():
    trainer = _trainer()
    try:
        for _ in range(3):
            trainer.step()
        assert episodes_trained(trainer) == 30
        means = [life.recent_mean for life in trainer.lifecycles]
        assert progress(trainer) == pytest.approx(sum(min(m, 60.0) for m in means) / 3)
        # Repetition 0 validated; repetition 1 trains above the criterion (it counts at it).
        protocol = protocol_of(trainer.config)
        solved = Lifecycle.from_state_dict(protocol, trainer.lifecycles[0].state_dict() | {"state": "solved"})
        high = Lifecycle.from_state_dict(protocol, trainer.lifecycles[1].state_dict() | {"recent": [100.0] * 20})
        trainer.lifecycles[0], trainer.lifecycles[1] = solved, high
        assert progress(trainer) == pytest.approx((60.0 + 60.0 + min(means[2], 60.0)) / 3)
        rows = standing_rows(trainer)
        assert [r["index"] for r in rows] == [0, 1, 2]
        assert [r["status"] for r in rows] == [State.SOLVED.value, State.TRAINING.value, State.TRAINING.value]
        assert all(r["train_episodes"] == 30 for r in rows)
    finally:
        trainer.pool.close()


def _trial(trial_id: str):
    from ray.tune.experiment import Trial
    from ray.tune.registry import register_trainable

    register_trainable("pgservice_unit", lambda config: None)
    return Trial("pgservice_unit", trial_id=trial_id, stub=True)


def _asha():
    from ray.tune.schedulers import ASHAScheduler

    from pgservice.orchestration.mark_scheduler import MarkScheduler

    inner = ASHAScheduler(time_attr="episodes_trained", metric="progress", mode="max", max_t=1000, grace_period=100,
                          reduction_factor=2)
    return MarkScheduler(inner, "episodes_trained")


def _result(episodes: int, value: float, mark: bool = True) -> dict:
    return {"episodes_trained": episodes, "progress": value, "at_mark": mark}


def test_the_scheduler_judges_each_mark_once_and_nothing_between_marks():
    sched = _asha()
    good, bad = _trial("good"), _trial("bad")
    for t in (good, bad):
        sched.on_trial_add(None, t)
    assert sched.on_trial_result(None, good, _result(100, 50.0)) == "CONTINUE"
    # a checkpoint report between marks is not judged, however bad
    assert sched.on_trial_result(None, bad, _result(117, 1.0, mark=False)) == "CONTINUE"
    assert sched.on_trial_result(None, bad, _result(100, 10.0)) == "STOP"
    # a restored trial reporting a mark again is not judged again (nor counted twice)
    assert sched.on_trial_result(None, good, _result(100, 0.0)) == "CONTINUE"
    assert sched.inner._brackets[0]._rungs[-1][1] == {"good": 50.0, "bad": 10.0}


def test_the_state_comes_back_onto_the_restored_trials_and_decides_the_same():
    from ray.tune.schedulers import MedianStoppingRule

    from pgservice.orchestration.mark_scheduler import MarkScheduler

    def median():
        return MarkScheduler(MedianStoppingRule(time_attr="episodes_trained", metric="progress", mode="max",
                                                grace_period=100, min_samples_required=1), "episodes_trained")

    sched = median()
    a, b = _trial("a"), _trial("b")
    for t in (a, b):
        sched.on_trial_add(None, t)
    for e in (100, 200, 300):  # a finished: its results, as Tune hands a completed trial's over
        sched.on_trial_complete(None, a, _result(e, 40.0))
    assert sched.on_trial_result(None, b, _result(100, 45.0)) == "CONTINUE"
    saved = sched.dump()

    restored = median()  # a --resume: a fresh scheduler, new Trial objects with the same ids
    a2, b2, c2 = _trial("a"), _trial("b"), _trial("c")
    restored.load(saved, [a2, b2, c2])
    assert set(restored.inner._results) == {a2, b2}  # keyed by the restored trials themselves
    assert restored.seen == {"b": 100}
    assert restored.on_trial_result(None, b2, _result(100, 0.0)) == "CONTINUE"  # seen: not judged again
    # b's best (45) against a's mean over [100, 200] (40): on, in the original and in the restored
    assert sched.on_trial_result(None, b, _result(200, 30.0)) == "CONTINUE"
    assert restored.on_trial_result(None, b2, _result(200, 30.0)) == "CONTINUE"
    restored.on_trial_add(None, c2)
    # c's best (38) against the median of a's mean (40) and b's ((45 + 30) / 2): below it. Had b's
    # repeated mark counted, b's mean would be (45 + 0 + 30) / 3 and c would go on.
    assert restored.on_trial_result(None, c2, _result(200, 38.0)) == "STOP"


def test_the_objective_orders_validated_sets_first_then_unvalidated_ones_by_progress():
    """Any validated repetition beats none; among sets with none, the better-training set ranks
    higher (what Optuna needs on an env where nothing validates early in a search)."""
    from pgservice.orchestration.results import objective_of

    solved = {"status": "solved", "validations": [480.0]}
    failed = {"status": "failed", "validations": [300.0]}
    one_of_two, _, mean_val = objective_of([solved, failed], progress=-500.0)
    assert one_of_two == pytest.approx(1e6 + 480.0) and mean_val == 480.0  # progress is not used
    learning, solved_count, mean_val = objective_of([failed, failed], progress=120.0)
    assert solved_count == 0 and mean_val != mean_val and learning == pytest.approx(-1e5 + 120.0)
    random_policy = objective_of([failed, failed], progress=-180.0)[0]
    no_progress = objective_of([failed], progress=float("nan"))[0]
    worse_env = objective_of([failed], progress=-1800.0)[0]  # Pendulum's returns stay far above -1e5
    assert one_of_two > learning > random_policy > worse_env > no_progress
    assert objective_of([failed]) == (no_progress, 0, pytest.approx(float("nan"), nan_ok=True))


@pytest.mark.parametrize("budget,grace,rf", [(600, 60, 2.0), (10_000, 3000, 3.0), (1000, 70, 3.5), (500, 490, 2.0)])
def test_a_trial_commits_at_exactly_the_marks_where_asha_can_stop_it(budget, grace, rf):
    """may_stop_between against Tune's own ASHA: a trial that falls below the leader from some
    mark on is stopped by ASHA at the first mark from there that may_stop_between names."""
    from types import SimpleNamespace

    from ray.tune.experiment import Trial
    from ray.tune.schedulers import ASHAScheduler

    from pgservice.orchestration.schedulers import may_stop_between

    spec = SimpleNamespace(scheduler="asha", grace_episodes=grace, reduction_factor=rf, max_budget=budget)
    every = 10
    marks = list(range(every, budget, every))
    named = [n for n in marks if may_stop_between(spec, n - every, n)]
    assert named and named[0] == grace
    for low_from in marks[:: max(1, len(marks) // 40)]:
        asha = ASHAScheduler(time_attr="t", metric="p", mode="max", max_t=budget, grace_period=grace,
                             reduction_factor=rf, brackets=1)
        leader, probe = (Trial("__fake", trial_id=name, stub=True) for name in ("leader", "probe"))
        asha.on_trial_add(None, leader)
        asha.on_trial_add(None, probe)
        stopped_at = None
        for n in marks:
            asha.on_trial_result(None, leader, {"t": n, "p": 1.0})
            if asha.on_trial_result(None, probe, {"t": n, "p": 2.0 if n < low_from else 0.5}) == "STOP":
                stopped_at = n
                break
        assert stopped_at == next((m for m in named if m >= low_from), None), (low_from, named)


def test_the_median_rule_may_stop_at_every_mark_from_grace_on_and_none_never():
    from types import SimpleNamespace

    from pgservice.orchestration.schedulers import may_stop_between

    median = SimpleNamespace(scheduler="median", grace_episodes=300)
    assert [n for n in range(100, 700, 100) if may_stop_between(median, n - 100, n)] == [300, 400, 500, 600]
    for name in ("none", "hyperband"):  # hyperband decides at its pause marks, which commit anyway
        assert not may_stop_between(SimpleNamespace(scheduler=name, grace_episodes=300), 200, 300)
