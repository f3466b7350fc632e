"""Would asynchronous repetitions with updates on the second core reach train_ratio 200?

    python benchmarks/async_estimate.py [--budget 10000] [--repetitions 20]

The engine steps every repetition in lockstep: an update waits for the longest of all R*f
episodes, then all R updates run batched on the same core. The alternative this script
prices: each repetition updates as soon as its own f episodes end, in a second process (no
GIL; threads are measured too), while the other repetitions keep stepping the one vector env.

It measures, then simulates; nothing here changes the engine.
1. A real engine run (the benchmark's: REINFORCE, the report's set) records, per repetition
   and update, the longest episode (env calls) and the steps (update rows).
2. On a rollout recorded late in a run: the rollout's cost per env call, and the update's
   cost against its rows and repetitions (batches of 1..R), each alone, and then with an
   update loop running at the same time in a second process and in a thread.
3. An event simulation replays the recorded episodes: first in lockstep, to check the model
   against the measured run, then asynchronously with the measured costs and contention.
   The asynchronous figure is optimistic: a repetition restarts its envs with no delay (a
   per-env reset CartPoleVectorEnv does not have) and moving rollouts and weights between
   processes costs nothing.
Prints a table and a JSON line.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import threading
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import pgservice.engine.trainer as trainer_module  # noqa: E402
from pgservice.engine.config import build_config  # noqa: E402
from pgservice.engine.rollout import Rollout, play  # noqa: E402

WARM_UPDATES = 150  # updates before the timed rollout: episodes of a trained policy


def _config(repetitions: int, budget: int = 10_000):
    return build_config({"algo": "reinforce", "repetitions": repetitions, "budget": budget})


def record_run(repetitions: int, budget: int) -> tuple[dict[int, list[tuple[int, int]]], int, float, float]:
    """Per repetition: [(env calls of its longest episode, its steps) per update]; calls; s."""
    trainer = trainer_module.Trainer(_config(repetitions, budget))
    real_play, real_update = trainer_module.play, trainer.update
    seq: dict[int, list[tuple[int, int]]] = {}
    timers = {"rollout": 0.0, "update": 0.0}
    calls = [0]

    def play_rec(*a, **k):
        t = time.perf_counter()
        out = real_play(*a, **k)
        if k.get("record", True):  # a training rollout (validation plays without a record)
            timers["rollout"] += time.perf_counter() - t
            calls[0] += int(np.ceil((out.lengths.max() + 1) / 4) * 4)
            for j, i in enumerate(trainer.active):
                seq.setdefault(i, []).append((int(out.lengths[j].max()) + 1, int(out.lengths[j].sum())))
        return out

    def update_rec(roll):
        t = time.perf_counter()
        out = real_update(roll)
        timers["update"] += time.perf_counter() - t
        return out

    trainer_module.play, trainer.update = play_rec, update_rec
    try:
        trainer.run()
    finally:
        trainer_module.play = real_play
    return seq, calls[0], timers["rollout"], timers["update"]


def _late_rollout(repetitions: int):
    trainer = trainer_module.Trainer(_config(repetitions))
    for _ in range(WARM_UPDATES):
        trainer.step()
    rows = len(trainer.active)
    env = trainer.pool.get(rows * trainer.config.update_every)
    policy = trainer.actor.numpy_policy()
    rng = np.random.default_rng(1)

    def roll() -> Rollout:
        return play(
            env,
            policy.logits,
            rows,
            trainer.config.update_every,
            rng,
            sigma=np.full(rows, trainer.sigma),
            gap_fn=policy.gap,
        )

    return trainer, roll


def _rollout_us_per_call(roll, seconds: float) -> float:
    started, calls = time.perf_counter(), 0
    while time.perf_counter() - started < seconds:
        calls += int(roll().lengths.max()) + 1
    return (time.perf_counter() - started) / calls * 1e6


def _update_ms(trainer, record: Rollout, seconds: float) -> float:
    started, n = time.perf_counter(), 0
    while time.perf_counter() - started < seconds:
        trainer.update(record)
        n += 1
    return (time.perf_counter() - started) / n * 1e3


def _worker(kind: str, repetitions: int, seconds: float, queue) -> None:
    torch.set_num_threads(1)
    trainer, roll = _late_rollout(repetitions)
    record = roll()
    queue.put("ready")
    queue.get()
    if kind == "rollout":
        queue.put(_rollout_us_per_call(roll, seconds))
    else:
        queue.put(_update_ms(trainer, record, seconds))


def contention(repetitions: int, seconds: float = 6.0) -> dict[str, float]:
    """Rollout us/call and batched update ms: alone, beside each other as processes, as threads."""
    out: dict[str, float] = {}
    ctx = mp.get_context("spawn")
    for kinds in (("rollout",), ("update",), ("rollout", "update")):
        queues = [ctx.Queue() for _ in kinds]
        procs = [ctx.Process(target=_worker, args=(k, repetitions, seconds, q)) for k, q in zip(kinds, queues)]
        for p in procs:
            p.start()
        for q in queues:
            q.get()
        for q in queues:
            q.put("go")
        for k, q in zip(kinds, queues):
            out[f"{k}_{'alone' if len(kinds) == 1 else 'beside_process'}"] = float(q.get())
        for p in procs:
            p.join()
    trainer, roll = _late_rollout(repetitions)
    record = roll()
    stop, done = threading.Event(), []

    def loop() -> None:
        started, n = time.perf_counter(), 0
        while not stop.is_set():
            trainer.update(record)
            n += 1
        done.append((time.perf_counter() - started) / n * 1e3)

    thread = threading.Thread(target=loop)
    thread.start()
    out["rollout_beside_thread"] = _rollout_us_per_call(roll, seconds)
    stop.set()
    thread.join()
    out["update_beside_thread"] = done[0]
    return out


def update_cost_model(repetitions: int) -> tuple[np.ndarray, list[dict[str, float]]]:
    """Fit ms = a + b * repetitions + c * rows on updates of 1..R repetitions (late rollouts)."""
    _, roll = _late_rollout(repetitions)
    record = roll()
    samples = []
    for g in sorted({1, 2, 5, repetitions // 2, repetitions}):
        for lo in (0, repetitions - g):
            part = slice(lo, lo + g)
            sub = Rollout(
                record.obs[part],
                record.actions[part],
                record.rewards[part],
                record.lengths[part],
                record.terminated[part],
            )
            trainer = trainer_module.Trainer(_config(g))
            ms = min(_update_ms(trainer, sub, 0.3) for _ in range(3))
            samples.append({"repetitions": g, "rows": sub.steps, "ms": ms})
    x = np.array([[1.0, s["repetitions"], s["rows"]] for s in samples])
    coef, *_ = np.linalg.lstsq(x, np.array([s["ms"] for s in samples]), rcond=None)
    return coef, samples


def simulate(seq: dict[int, list[tuple[int, int]]], call_us: float, update_ms, asynchronous: bool) -> tuple[int, float]:
    """Replay the recorded episodes; returns (env calls, training seconds).

    Lockstep: every round waits for the longest episode of all, then one batched update.
    Asynchronous: a repetition's update starts (in a second process, FIFO, repetitions that
    finish at the same call batched) when its episodes end; its envs wait until it is done,
    the others keep stepping.
    """
    if not asynchronous:
        rounds = max(len(s) for s in seq.values())
        calls, seconds = 0, 0.0
        for k in range(rounds):
            live = [s[k] for s in seq.values() if len(s) > k]
            c = int(np.ceil(max(n for n, _ in live) / 4) * 4)
            calls += c
            seconds += c * call_us / 1e6 + update_ms(len(live), sum(r for _, r in live)) / 1e3
        return calls, seconds
    now, busy_until, calls = 0.0, 0.0, 0
    left = {i: s[0][0] for i, s in seq.items()}  # env calls until the repetition's episodes end
    index = dict.fromkeys(seq, 0)
    ready_at: dict[int, float] = {}
    while left or ready_at:
        if left:
            now += call_us / 1e6
            calls += 1
            ending = [i for i in left if left[i] <= 1]
            for i in left:
                left[i] -= 1
            if ending:
                start = max(now, busy_until)
                rows = sum(seq[i][index[i]][1] for i in ending)
                busy_until = start + update_ms(len(ending), rows) / 1e3
                for i in ending:
                    del left[i]
                    ready_at[i] = busy_until
        else:
            now = max(now, min(ready_at.values()))
        for i in [i for i, t in ready_at.items() if t <= now]:
            del ready_at[i]
            index[i] += 1
            if index[i] < len(seq[i]):
                left[i] = seq[i][index[i]][0]
    return calls, now


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--budget", type=int, default=10_000)
    ap.add_argument("--repetitions", type=int, default=20)
    ap.add_argument("--reference-steps-per-s", type=float, nargs="*", default=[5_000.0, 6_000.0, 7_000.0])
    args = ap.parse_args()
    torch.set_num_threads(1)

    seq, calls, rollout_s, update_s = record_run(args.repetitions, args.budget)
    steps = sum(r for s in seq.values() for _, r in s)
    cont = contention(args.repetitions)
    coef, samples = update_cost_model(args.repetitions)

    def cost(slow: float):
        return lambda g, rows: slow * float(coef[0] + coef[1] * g + coef[2] * rows)

    alone_us, beside_us = cont["rollout_alone"], cont["rollout_beside_process"]
    update_slow = cont["update_beside_process"] / cont["update_alone"]
    lock_calls, lock_s = simulate(seq, alone_us, cost(1.0), asynchronous=False)
    async_calls, async_s = simulate(seq, beside_us, cost(update_slow), asynchronous=True)
    ideal_calls, ideal_s = simulate(seq, alone_us, cost(1.0), asynchronous=True)
    out = {
        "steps": steps,
        "measured": {
            "env_calls": calls,
            "rollout_s": round(rollout_s, 2),
            "update_s": round(update_s, 2),
            "train_s": round(rollout_s + update_s, 2),
        },
        "contention": {k: round(v, 2) for k, v in cont.items()},
        "update_ms_model": {
            "a": round(coef[0], 3),
            "per_repetition": round(coef[1], 4),
            "per_row_us": round(coef[2] * 1e3, 4),
            "samples": samples,
        },
        "lockstep_model": {"env_calls": lock_calls, "train_s": round(lock_s, 2)},
        "async_second_process": {"env_calls": async_calls, "train_s": round(async_s, 2)},
        "async_no_contention": {"env_calls": ideal_calls, "train_s": round(ideal_s, 2)},
        "ratio_at_reference": {
            str(int(ref)): {
                "measured_lockstep": round(steps / (rollout_s + update_s) / ref, 1),
                "async_second_process": round(steps / async_s / ref, 1),
                "async_no_contention": round(steps / ideal_s / ref, 1),
            }
            for ref in args.reference_steps_per_s
        },
    }
    rows = [
        ("training steps", f"{steps:,}"),
        ("measured run: env calls / train s", f"{calls:,} / {rollout_s + update_s:.1f}"),
        ("lockstep model: env calls / train s", f"{lock_calls:,} / {lock_s:.1f}"),
        (
            "rollout us/call alone / beside a process / beside a thread",
            f"{alone_us:.1f} / {beside_us:.1f} / {cont['rollout_beside_thread']:.1f}",
        ),
        (
            "batched update ms alone / beside a process / beside a thread",
            f"{cont['update_alone']:.1f} / {cont['update_beside_process']:.1f} / {cont['update_beside_thread']:.1f}",
        ),
        ("update ms = a + b*reps + c*rows", f"{coef[0]:.3f} + {coef[1]:.4f} r + {coef[2] * 1e3:.4f} us/row"),
        ("async, second process: env calls / train s", f"{async_calls:,} / {async_s:.1f}"),
        ("async, no contention: env calls / train s", f"{ideal_calls:,} / {ideal_s:.1f}"),
    ]
    for ref in args.reference_steps_per_s:
        r = out["ratio_at_reference"][str(int(ref))]
        rows.append(
            (
                f"ratio at {ref:,.0f} steps/s: measured / async / async ideal",
                f"{r['measured_lockstep']:.0f} / {r['async_second_process']:.0f} / {r['async_no_contention']:.0f}",
            )
        )
    width = max(len(r[0]) for r in rows)
    for name, value in rows:
        print(f"{name:<{width}}  {value:>22}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
