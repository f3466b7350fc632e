"""The trainer: determinism, checkpoints, NaN isolation, finished repetitions leave the batch."""

import numpy as np
import torch

from pgservice.engine.config import build_config
from pgservice.engine.trainer import Trainer

# A protocol scaled down so a few hundred episodes exercise every transition.
FAST = {
    "budget": 300,
    "criterion": 25.0,
    "criterion_window": 20,
    "validation_episodes": 50,
    "validation_threshold": 30.0,
}


class Recorder:
    def __init__(self):
        self.updates, self.validations, self.finished = [], [], []
        self.order = []  # ("update", rows) and ("finish", index), as they came

    def on_update(self, e):
        self.updates.append(e)
        self.order.append(("update", list(e.rows)))

    def on_validation(self, e):
        self.validations.append(e)

    def on_finish(self, e):
        self.finished.append(e)
        self.order.append(("finish", e.result.index))


def results(cfg):
    return [r.as_dict() | {"wall_seconds": 0} for r in Trainer(cfg).run()]


def test_same_config_and_seed_give_identical_results():
    cfg = build_config({"algo": "actor-critic", "repetitions": 3, **FAST})
    assert results(cfg) == results(cfg)
    other = build_config({"algo": "actor-critic", "repetitions": 3, "seed": 7, **FAST})
    assert results(other) != results(cfg)


def test_every_transition_is_reported_and_finished_repetitions_leave_the_batch():
    cfg = build_config({"algo": "reinforce", "repetitions": 4, **FAST})
    rec = Recorder()
    trainer = Trainer(cfg, rec)
    out = trainer.run()
    assert len(out) == 4 and len(rec.finished) == 4
    assert {r.status for r in out} <= {"solved", "failed"}
    assert rec.validations, "the scaled-down protocol should validate at least once"
    for r in out:
        assert r.train_episodes <= cfg.budget
        assert len(r.validations) <= cfg.max_attempts
    # A repetition is in every update until it finishes and in none after; these seeds finish
    # at different updates, so the batch shrinks while others still train.
    assert rec.updates[0].rows == [0, 1, 2, 3]
    active = {0, 1, 2, 3}
    for kind, what in rec.order:
        if kind == "update":
            assert set(what) == active, (what, active)
        else:
            active.remove(what)
    assert not active
    sizes = [len(e.rows) for e in rec.updates]
    assert sizes == sorted(sizes, reverse=True) and len(set(sizes)) > 2, sizes
    # each update reports exactly f episodes per repetition (or what is left of the budget)
    for e in rec.updates:
        assert all(len(x) == cfg.update_every for x in e.returns)
    # the episode indices of a repetition are contiguous from 0
    for i in range(4):
        firsts = [e.first_episode[e.rows.index(i)] for e in rec.updates if i in e.rows]
        assert firsts == list(range(0, 10 * len(firsts), 10))


def test_checkpoint_resume_is_bit_identical():
    cfg = build_config({"algo": "actor-critic", "repetitions": 3, **FAST})
    straight = results(cfg)
    first = Trainer(cfg)
    for _ in range(7):
        first.step()
    state = first.state_dict()
    resumed = Trainer(cfg)
    resumed.load_state_dict(state)
    out = [r.as_dict() | {"wall_seconds": 0} for r in resumed.run()]
    assert out == straight


def test_nan_in_one_repetition_fails_only_that_one():
    cfg = build_config({"algo": "actor-critic", "repetitions": 3, "budget": 200})
    trainer = Trainer(cfg)
    trainer.step()
    with torch.no_grad():
        trainer.actor.params[0][1] = float("nan")
    out = trainer.run()
    assert out[1].status == "failed" and out[1].reason == "nan"
    assert out[1].train_episodes == 20
    for r in (out[0], out[2]):
        assert r.reason != "nan" and r.train_episodes > 20


def test_partial_last_update_respects_the_budget():
    cfg = build_config({"algo": "reinforce", "repetitions": 2, "budget": 105, "update_every": 20})
    rec = Recorder()
    out = Trainer(cfg, rec).run()
    assert [r.train_episodes for r in out] == [105, 105]
    assert [len(x) for x in rec.updates[-1].returns] == [5, 5]


def test_sigma_anneals_once_per_update():
    cfg = build_config({"algo": "reinforce", "repetitions": 1, "budget": 100, "sigma": 0.1, "anneal": 0.5})
    rec = Recorder()
    Trainer(cfg, rec).run()
    np.testing.assert_allclose([e.sigma[0] for e in rec.updates[:3]], [0.05, 0.025, 0.0125])


def _one_update(cfg, chunk_rows, monkeypatch):
    import pgservice.engine.update as update_module

    monkeypatch.setattr(update_module, "UPDATE_CHUNK_ROWS", chunk_rows)
    trainer = Trainer(cfg)
    policy = trainer.actor.numpy_policy()
    from pgservice.engine.rollout import play

    env = trainer.pool.get(cfg.repetitions * cfg.update_every)
    roll = play(env, policy.logits, cfg.repetitions, cfg.update_every, np.random.default_rng(4),
                sigma=np.full(cfg.repetitions, 0.1), gap_fn=policy.gap)
    a, c = update_module.update(roll, trainer.rule, trainer.dist, trainer.actor, trainer.critic)
    trainer.pool.close()
    nets = [trainer.actor] + ([trainer.critic] if trainer.critic else [])
    # the accumulated gradients (Adam's first step moves by ~lr * sign(g) only)
    return roll, a, c, [p.grad.clone() for net in nets for p in net.params]


def test_update_in_chunks_equals_one_pass(monkeypatch):
    """Chunks of a few rows (repetitions leaving as their packed steps run out) give the
    losses and the gradients of a single pass over the whole [R, S] batch."""
    for algo, extra in (("reinforce", {}), ("actor-critic", {"depth": 5})):
        cfg = build_config({"algo": algo, "repetitions": 3, **extra})
        roll, a1, c1, p1 = _one_update(cfg, 10**9, monkeypatch)
        counts = roll.lengths.sum(1)
        assert len(set(counts.tolist())) > 1, "the test needs repetitions of unequal length"
        _, a2, c2, p2 = _one_update(cfg, 7, monkeypatch)  # 2 steps per repetition per chunk
        np.testing.assert_allclose(a2, a1, rtol=1e-5)
        if c1 is not None:
            np.testing.assert_allclose(c2, c1, rtol=1e-5)
        for x, y in zip(p1, p2):
            assert x.abs().max() > 0
            torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-5)
