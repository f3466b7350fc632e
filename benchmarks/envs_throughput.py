"""Engine throughput on any env, beside the backend's raw rate and a direct one-env loop.

    python benchmarks/envs_throughput.py [--envs CartPole-v1,Acrobot-v1,...] [--repetitions 20] [--runs 3]

For each env, in one process and alternating run by run (median of --runs):
- raw: the backend's vector env of the engine's batch size (repetitions x f envs) stepped with
  random actions drawn beforehand; every env step counts;
- engine: the Trainer's training steps per second (REINFORCE with the env's preset set,
  `--updates` updates, the criterion out of reach so nothing validates); steps that belong to
  an episode;
- direct: the report's REINFORCE loop written directly on one env (benchmarks/direct_reference.py,
  Box actions with the same Gaussian rule), in a fresh process.
Prints a table and one JSON line; targets (issue 13): engine >= 0.5x raw at 20 repetitions,
and CartPole's engine/direct ratio within 5 % of the parent commit's.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
warnings.filterwarnings("ignore")

from pgservice.engine.config import build_config  # noqa: E402
from pgservice.engine.envs import VectorEnvPool  # noqa: E402
from pgservice.engine.trainer import Trainer  # noqa: E402

ENVS = ["CartPole-v1", "Acrobot-v1", "Pendulum-v1", "InvertedPendulum-v5", "LunarLander-v3"]


def engine_config(env_id: str, repetitions: int):
    # criterion out of reach: a repetition only trains (every figure is a training step)
    return build_config({"env": env_id, "algo": "reinforce", "repetitions": repetitions, "budget": 100_000,
                         "criterion": 1e9, "validation_threshold": 1e9})


def raw_rate(env_id: str, backend: str, num_envs: int, seconds: float = 3.0) -> float:
    pool = VectorEnvPool(env_id, backend)
    env = pool.get(num_envs)
    env.reset(seed=0)
    space = env.single_action_space
    rng = np.random.default_rng(0)
    if hasattr(space, "n"):
        actions = rng.integers(0, space.n, (256, num_envs)).astype(np.int64)
    else:
        actions = rng.uniform(space.low, space.high, (256, num_envs, space.shape[0])).astype(np.float32)
    steps = 0
    started = time.perf_counter()
    while time.perf_counter() - started < seconds:
        for a in actions[:64]:
            env.step(a)
        steps += 64 * num_envs
    rate = steps / (time.perf_counter() - started)
    pool.close()
    return rate


def engine_rate(env_id: str, repetitions: int, updates: int) -> tuple[float, str]:
    trainer = Trainer(engine_config(env_id, repetitions))
    trainer.step()  # warm-up: env construction, first buffers
    steps, elapsed = trainer.train_steps, trainer.elapsed
    for _ in range(updates):
        trainer.step()
    rate = (trainer.train_steps - steps) / (trainer.elapsed - elapsed)
    backend = trainer.env_info.backend
    trainer.pool.close()
    return rate, backend


def direct_rate(env_id: str, trajectories: int) -> float:
    script = Path(__file__).resolve().parent / "direct_reference.py"
    out = subprocess.run([sys.executable, str(script), "--trajectories", str(trajectories), "--env", env_id],
                         check=True, capture_output=True, text=True)
    d = json.loads(out.stdout.strip().splitlines()[-1])
    return d["steps"] / d["seconds"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--envs", default=",".join(ENVS))
    ap.add_argument("--repetitions", type=int, default=20)
    ap.add_argument("--updates", type=int, default=10)
    ap.add_argument("--direct-trajectories", type=int, default=100)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    results = {}
    for env_id in args.envs.split(","):
        cfg = engine_config(env_id, args.repetitions)
        n = cfg.repetitions * cfg.update_every
        raws, engines, directs, syncs = [], [], [], []
        backend = None
        for _ in range(args.runs):  # alternating, so drift on the VM reaches all three alike
            rate, backend = engine_rate(env_id, args.repetitions, args.updates)
            engines.append(rate)
            raws.append(raw_rate(env_id, backend, n))
            if backend != "gymnasium":  # Gymnasium's own rate beside EnvPool's
                syncs.append(raw_rate(env_id, "gymnasium", n))
            directs.append(direct_rate(env_id, args.direct_trajectories))
        raw, eng, direct = (statistics.median(x) for x in (raws, engines, directs))
        results[env_id] = {"backend": backend, "batch_envs": n, "raw_steps_per_s": round(raw),
                           "engine_steps_per_s": round(eng),
                           "direct_steps_per_s": round(direct), "engine_over_raw": round(eng / raw, 3),
                           "gymnasium_raw_steps_per_s": round(statistics.median(syncs)) if syncs else None,
                           "engine_over_direct": round(eng / direct, 2),
                           "runs": {"raw": [round(x) for x in raws], "engine": [round(x) for x in engines],
                                    "direct": [round(x) for x in directs], "gymnasium_raw": [round(x) for x in syncs]}}
    header = (f"{'env':<22}{'backend':>10}{'envs':>6}{'raw/s':>12}{'gym raw/s':>11}{'engine/s':>12}{'direct/s':>10}"
              f"{'eng/raw':>9}{'eng/direct':>11}")
    print(header)
    for env_id, r in results.items():
        sync = f"{r['gymnasium_raw_steps_per_s']:,}" if r["gymnasium_raw_steps_per_s"] else "-"
        print(f"{env_id:<22}{r['backend']:>10}{r['batch_envs']:>6}{r['raw_steps_per_s']:>12,}{sync:>11}"
              f"{r['engine_steps_per_s']:>12,}"
              f"{r['direct_steps_per_s']:>10,}{r['engine_over_raw']:>9.3f}{r['engine_over_direct']:>11.1f}")
    out = {"repetitions": args.repetitions, "updates": args.updates, "runs": args.runs, "envs": results,
           "machine": f"{platform.node()} {platform.machine()} 1 torch thread"}
    print(json.dumps(out))
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
