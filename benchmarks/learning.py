"""Learning results on any env: the preset's selected set under the full protocol.

    python benchmarks/learning.py --env Acrobot-v1 --algo actor-critic [--repetitions 5] [--budget 10000] [--seed 0]
                                  [--set '{"lr_actor": 0.003}']

Trains `--repetitions` repetitions of the env's preset set (plus `--set`) with the engine, the
full protocol (criterion, validation, up to 4 attempts, retraining), `--budget` episodes each,
and prints a table and one JSON line: validated repetitions, each one's final validation
mean, episodes to the criterion, the wall time. Results go in benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
warnings.filterwarnings("ignore")

from pgservice.engine.config import build_config  # noqa: E402
from pgservice.engine.presets import preset_file  # noqa: E402
from pgservice.engine.trainer import Trainer  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--env", required=True)
    ap.add_argument("--algo", default="actor-critic")
    ap.add_argument("--repetitions", type=int, default=5)
    ap.add_argument("--budget", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", default="{}", help="JSON of config fields on top of the preset")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = build_config({"env": args.env, "algo": args.algo, "repetitions": args.repetitions, "budget": args.budget,
                        "seed": args.seed, **json.loads(args.set)})
    started = time.perf_counter()
    trainer = Trainer(cfg)
    results = trainer.run()
    wall = time.perf_counter() - started
    solved = [r for r in results if r.status == "solved"]
    finals = [r.validations[-1] if r.validations else None for r in results]
    out = {"env": args.env, "algo": args.algo, "variant": cfg.variant, "preset": str(preset_file(args.env)),
           "config": cfg.model_dump(mode="json"), "validated": len(solved), "repetitions": len(results),
           "threshold": cfg.validation_threshold, "criterion": cfg.criterion,
           "final_validation_means": finals,
           "mean_validation_of_validated": (sum(r.validations[-1] for r in solved) / len(solved)) if solved else None,
           "best_final_validation": max((f for f in finals if f is not None), default=None),
           "criterion_episodes": [r.criterion_episodes for r in results],
           "train_episodes": [r.train_episodes for r in results], "statuses": [r.status for r in results],
           "reasons": [r.reason for r in results], "wall_seconds": round(wall, 1), "backend": trainer.env_info.backend,
           "train_steps": trainer.train_steps,
           "machine": f"{platform.node()} {platform.machine()} 1 torch thread"}
    print(f"{args.env} {cfg.variant}: {len(solved)}/{len(results)} validated at {cfg.validation_threshold:g} "
          f"(criterion {cfg.criterion:g}), wall {wall:.0f} s, backend {trainer.env_info.backend}")
    for r in results:
        print(f"  seed {r.seed}: {r.status:<7} {r.reason or '':<10} episodes {r.train_episodes:>6}  criterion at "
              f"{r.criterion_episodes}  validations {[round(v, 1) for v in r.validations]}")
    print(json.dumps(out))
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
