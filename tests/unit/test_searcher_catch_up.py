"""A restored search algorithm that still holds an ended trial as live (a torn Tune snapshot)
gives new trials again once SearcherCatchUp has run: with real Tune searchers, saved and
restored through their own files."""

import pytest
from ray import cloudpickle, tune

from pgservice.orchestration.search import search_algorithm
from pgservice.orchestration.searcher_catch_up import SearcherCatchUp


def _noop(config):
    pass


def _experiment():
    from ray.tune.experiment import Experiment

    return Experiment("catch-up", run=_noop, config={"sigma": tune.choice([0.1, 0.2, 0.3])}, num_samples=3)


def _random():
    gen = search_algorithm("random", seed=1, max_concurrent=1)
    gen.add_configurations([_experiment()])
    return gen


def test_a_random_search_restored_with_an_ended_trial_still_live_goes_on(tmp_path):
    gen = _random()
    first = gen.next_trial()
    assert first is not None and gen.next_trial() is None  # one at a time
    gen.save_to_dir(str(tmp_path), session_str="s")  # the searcher's file, taken while `first` ran
    # ... then `first` ends and the experiment state records it; the driver is killed with
    # the searcher's file from before. Restored:
    restored = _random()
    restored.restore_from_dir(str(tmp_path))
    first.set_status("TERMINATED")
    assert restored.next_trial() is None  # what hung `tune --resume`: waits for `first` forever
    catch_up = SearcherCatchUp(restored)
    catch_up.on_step_begin(iteration=0, trials=[first])
    second = restored.next_trial()
    assert second is not None and second.trial_id != first.trial_id
    assert second.trial_id.endswith("_00001")  # the sample after `first`: nothing skipped
    # Once a run: a later step changes nothing (the live `second` stays live).
    second.set_status("TERMINATED")
    catch_up.on_step_begin(iteration=1, trials=[first, second])
    assert restored.next_trial() is None


def test_an_agreeing_snapshot_is_left_as_it_is(tmp_path):
    gen = _random()
    first = gen.next_trial()
    first.set_status("TERMINATED")
    gen.on_trial_complete(first.trial_id)
    second = gen.next_trial()  # running: live in the searcher, RUNNING in the experiment
    second.set_status("RUNNING")
    SearcherCatchUp(gen).on_step_begin(iteration=0, trials=[first, second])
    assert gen.next_trial() is None  # `second` still counts against the limit


def _optuna():
    from ray.tune.search import SearchGenerator

    limiter = search_algorithm("optuna", seed=1, max_concurrent=1, metric="objective")
    assert limiter.set_search_properties("objective", "max", {"sigma": tune.uniform(0.1, 0.3)})
    return limiter, SearchGenerator(limiter)  # as Tune runs a Searcher


def test_optuna_is_told_the_ended_trial_with_its_result(tmp_path):
    from ray.tune.experiment import Trial

    tune.register_trainable("catch-up-optuna", _noop)
    limiter, generator = _optuna()
    assert limiter.suggest("t1") is not None and limiter.suggest("t2") is None
    generator.save_to_dir(str(tmp_path), session_str="s")  # while t1 runs
    restored, restored_generator = _optuna()
    restored_generator.restore_from_dir(str(tmp_path))
    assert restored.suggest("t2") is None
    ended = Trial("catch-up-optuna", trial_id="t1", stub=True)
    ended.set_status("TERMINATED")
    ended.update_last_result({"objective": 42.0})
    SearcherCatchUp(restored).on_step_begin(iteration=0, trials=[ended])
    assert restored.suggest("t2") is not None
    study = restored.searcher._ot_study  # optuna's study: the ended trial's value arrived
    assert [t.value for t in study.trials if t.state.name == "COMPLETE"] == [pytest.approx(42.0)]


def test_the_tuner_pickle_keeps_the_callback_on_the_searcher_tune_runs(tmp_path):
    gen = _random()
    catch_up = SearcherCatchUp(gen)
    catch_up.on_step_begin(iteration=0, trials=[])
    # Tune pickles the search algorithm (tune_config) and the callbacks (run_config) together.
    searcher, callback = cloudpickle.loads(cloudpickle.dumps((gen, catch_up)))
    assert callback.search_alg is searcher
    assert callback.done is False  # a restored run catches up again
