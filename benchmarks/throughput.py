"""Engine throughput against the report's loop written directly, in one run.

    python benchmarks/throughput.py [--direct-trajectories 1000] [--budget 10000] [--repetitions 20] [--breakdown]
                                    [--also 5,50]

Prints a table and a JSON line with direct_train_steps_per_s, engine_train_steps_per_s,
train_ratio and validation_1000_seconds. Both sides train REINFORCE with the report's
selected set (sigma 0.0671, gamma 0.9975, f 10) on CartPole-v1, one torch thread each.
`--also` trains the engine again at each of these repetition counts (a sweep's trial has 5:
its batches are small) and reports its rate there (engine_at_repetitions).
Steps are environment steps that belong to a training episode (masked steps excluded).
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pgservice.engine.config import build_config  # noqa: E402
from pgservice.engine.envs import VectorEnvPool  # noqa: E402
from pgservice.engine.policy import NumpyPolicy  # noqa: E402
from pgservice.engine.rollout import play  # noqa: E402
from pgservice.engine.trainer import Trainer  # noqa: E402


class _Keep:
    """Reporter that keeps the finished actors, to time a validation of a trained policy."""

    def __init__(self) -> None:
        self.finished: list = []

    def on_update(self, event) -> None:
        pass

    def on_validation(self, event) -> None:
        pass

    def on_finish(self, event) -> None:
        self.finished.append(event)


def time_validation(actor: torch.nn.Module, episodes: int = 1000, repeats: int = 3) -> float:
    """A trained actor's 1000-episode validation, on the path the trainer's validation takes."""
    pool = VectorEnvPool("CartPole-v1")
    env = pool.get(episodes)
    tensors = []
    for layer in (m for m in actor if isinstance(m, torch.nn.Linear)):
        tensors += [layer.weight.detach().numpy().T[None].copy(), layer.bias.detach().numpy()[None, None].copy()]
    best = float("inf")
    for k in range(repeats):
        policy = NumpyPolicy(tensors)
        started = time.perf_counter()
        play(env, policy.logits, 1, episodes, np.random.default_rng(k), record=False, gap_fn=policy.gap)
        best = min(best, time.perf_counter() - started)
    pool.close()
    return best


def run_direct_process(trajectories: int) -> dict[str, float]:
    script = Path(__file__).resolve().parent / "direct_reference.py"
    out = subprocess.run(
        [sys.executable, str(script), "--trajectories", str(trajectories)],
        check=True, capture_output=True, text=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def _breakdown(trainer: Trainer) -> dict[str, float]:
    """Wrap the trainer's rollouts, updates and training env steps with timers (--breakdown)."""
    import pgservice.engine.trainer as trainer_module

    parts = {"rollout_seconds": 0.0, "update_seconds": 0.0, "env_step_seconds": 0.0, "env_calls": 0.0}
    clock = time.perf_counter
    real_play, real_update, real_get = trainer_module.play, trainer.update, trainer.pool.get
    training = [False]

    def play(*a, **k):
        training[0] = k.get("record", True)  # validation plays without a record
        t = clock()
        out = real_play(*a, **k)
        if training[0]:
            parts["rollout_seconds"] += clock() - t
        return out

    def update(*a, **k):
        t = clock()
        out = real_update(*a, **k)
        parts["update_seconds"] += clock() - t
        return out

    def get(num_envs):
        env = real_get(num_envs)
        if not getattr(env, "_timed", False):
            step = env.step

            def timed_step(actions):
                t = clock()
                out = step(actions)
                if training[0]:
                    parts["env_step_seconds"] += clock() - t
                    parts["env_calls"] += 1
                return out

            env.step, env._timed = timed_step, True
        return env

    trainer_module.play, trainer.update, trainer.pool.get = play, update, get
    return parts


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--direct-trajectories", type=int, default=1000)
    ap.add_argument("--budget", type=int, default=10_000)
    ap.add_argument("--repetitions", type=int, default=20)
    ap.add_argument("--json", type=Path, default=None, help="also write the JSON here")
    ap.add_argument("--breakdown", action="store_true", help="time rollouts, env steps and updates (adds timers)")
    ap.add_argument("--also", default="5,50", help="repetition counts the engine is also timed at ('' for none)")
    args = ap.parse_args()
    torch.set_num_threads(1)

    # The direct loop's rate moves by +-10 % between runs on this VM: it is measured before
    # and after the engine and the ratio taken against the mean of the two. Each runs in a
    # fresh process, so the engine's process settings (memory.py) do not reach it.
    direct = [run_direct_process(args.direct_trajectories)]

    config = build_config({"algo": "reinforce", "repetitions": args.repetitions, "budget": args.budget})
    keep = _Keep()
    trainer = Trainer(config, keep)
    parts = _breakdown(trainer) if args.breakdown else None
    started = time.perf_counter()
    results = trainer.run()
    wall = time.perf_counter() - started
    direct.append(run_direct_process(args.direct_trajectories))
    direct_rates = [d["steps"] / d["seconds"] for d in direct]
    direct_rate = sum(direct_rates) / len(direct_rates)
    train_seconds = trainer.elapsed - trainer.validation_seconds
    engine_rate = trainer.train_steps / train_seconds
    solved = [e for e in keep.finished if e.result.status == "solved"]
    probe = (solved or keep.finished)[0]
    validation_seconds = time_validation(probe.actor)

    out = {
        "direct_train_steps_per_s": round(direct_rate, 1),
        "direct_runs_steps_per_s": [round(x, 1) for x in direct_rates],
        "engine_train_steps_per_s": round(engine_rate, 1),
        "train_ratio": round(engine_rate / direct_rate, 2),
        "validation_1000_seconds": round(validation_seconds, 4),
        "validation_policy_solved": probe.result.status == "solved",
        "direct_steps": direct[0]["steps"],
        "engine_train_steps": trainer.train_steps,
        "engine_validation_steps": trainer.validation_steps,
        "engine_wall_seconds": round(wall, 2),
        "engine_validation_seconds": round(trainer.validation_seconds, 2),
        "solved": sum(r.status == "solved" for r in results),
        "repetitions": args.repetitions,
        "budget": args.budget,
        "machine": f"{platform.node()} {platform.machine()} {torch.get_num_threads()} torch thread",
    }
    rows = [
        ("direct loop, train steps/s", f"{direct_rate:,.0f}"),
        ("engine, train steps/s", f"{engine_rate:,.0f}"),
        ("train_ratio (target >= 200)", f"{out['train_ratio']:.1f}"),
        ("1000-episode validation, s (target <= 0.5)", f"{validation_seconds:.3f}"),
        ("engine wall, s", f"{wall:.1f}"),
        ("solved", f"{out['solved']}/{args.repetitions}"),
    ]
    out["engine_at_repetitions"] = {}
    for reps in [int(x) for x in args.also.split(",") if x.strip()]:
        other = Trainer(build_config({"algo": "reinforce", "repetitions": reps, "budget": args.budget}), None)
        t = time.perf_counter()
        done = other.run()
        rate = other.train_steps / (other.elapsed - other.validation_seconds)
        out["engine_at_repetitions"][str(reps)] = {
            "engine_train_steps_per_s": round(rate, 1), "wall_seconds": round(time.perf_counter() - t, 2),
            "solved": sum(r.status == "solved" for r in done), "train_steps": other.train_steps}
        rows.append((f"engine at {reps} repetitions, train steps/s", f"{rate:,.0f}"))
    if parts is not None:
        out["breakdown"] = {k: round(v, 3) for k, v in parts.items()}
        out["breakdown"]["env_step_us_per_call"] = round(parts["env_step_seconds"] / parts["env_calls"] * 1e6, 1)
        out["breakdown"]["rollout_us_per_call"] = round(parts["rollout_seconds"] / parts["env_calls"] * 1e6, 1)
        out["breakdown"]["live_envs_per_call"] = round(trainer.train_steps / parts["env_calls"], 1)
        rows += [
            ("training rollouts, s", f"{parts['rollout_seconds']:.1f}"),
            ("  of which env.step, s", f"{parts['env_step_seconds']:.1f}"),
            ("updates, s", f"{parts['update_seconds']:.1f}"),
            ("env calls (training)", f"{int(parts['env_calls']):,}"),
            ("live envs per call", f"{out['breakdown']['live_envs_per_call']:.1f}"),
        ]
    width = max(len(r[0]) for r in rows)
    for name, value in rows:
        print(f"{name:<{width}}  {value:>12}")
    print(json.dumps(out))
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
