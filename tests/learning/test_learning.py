"""Learning, with the report's selected sets under the full protocol (SPEC.md).

These are the slow tier (a minute or two each on 2 cores) and run in CI.
"""

import pytest

from pgservice.engine.config import build_config
from pgservice.engine.trainer import Trainer

pytestmark = pytest.mark.slow


def test_actor_critic_selected_set_solves_v2_in_at_least_4_of_5():
    cfg = build_config({"algo": "actor-critic", "repetitions": 5, "seed": 0})
    results = Trainer(cfg).run()
    solved = [r for r in results if r.status == "solved"]
    assert len(solved) >= 4, [r.as_dict() for r in results]
    for r in solved:
        assert r.validations[-1] >= 475.0
        assert r.train_episodes <= 10_000


def test_reinforce_selected_set_reaches_the_training_criterion_in_at_least_3_of_5():
    cfg = build_config({"algo": "reinforce", "repetitions": 5, "seed": 0})
    results = Trainer(cfg).run()
    reached = [r for r in results if r.criterion_episodes is not None]
    assert len(reached) >= 3, [r.as_dict() for r in results]
