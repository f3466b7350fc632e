"""Sweep benchmarks: a full default sweep's wall time, Ray Tune's overhead, and early stopping.

    python benchmarks/sweep.py sweep --algo reinforce            # 10 sets x 5 reps, full protocol
    python benchmarks/sweep.py overhead --algo reinforce --num-samples 4 --budget 3000 --repeat 3
    python benchmarks/sweep.py scheduler --algo actor-critic --scheduler asha --repeat 3
    python benchmarks/sweep.py scheduler --algo actor-critic --search optuna --num-samples 30 --scheduler median

`sweep` runs `pgservice tune --algo ALGO` with the defaults in a scratch directory and
reports its wall time and per-trial figures. `overhead` runs a sweep with one trial at a
time, then the same sets one after another with `pgservice train` (one process per set, as
a user would without Ray), and compares: Ray's cost is the difference in wall time, and per
trial Tune's time minus the engine's own time (setup, commits, checkpoints, reports).
`scheduler` runs the same sweep (the defaults, or --search/--num-samples) without a scheduler
and with `--scheduler`, --repeat pairs in alternating order, and compares wall times (median
of the pairs' ratios), best sets and objectives, and how many trials were stopped.
Prints a table and a JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def timed(cmd: list[str], cwd: Path) -> tuple[float, subprocess.CompletedProcess]:
    """Run cmd in cwd as a user would (the embedded store under cwd, no cluster); its wall time."""
    env = {**{k: v for k, v in os.environ.items() if k not in ("MLFLOW_TRACKING_URI", "RAY_ADDRESS")},
           "PGSERVICE_HOME": str(cwd)}
    started = time.perf_counter()
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - started
    if proc.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed:\n{proc.stderr[-3000:]}")
    return wall, proc


def pgservice(args: list[str], cwd: Path) -> tuple[float, subprocess.CompletedProcess]:
    return timed([sys.executable, "-m", "pgservice", *args], cwd)


# What a trial reports of its time outside the trainer (orchestration/trial.py); absent before it.
WAITS = ("commit_seconds", "tune_report_seconds", "checkpoint_seconds")


def trial_times(storage: Path, name: str) -> list[dict]:
    """Tune's view of each trial: its last result (time_total_s, trainer_seconds, ...)."""
    out = []
    for d in sorted((storage / name).glob("run_trial_*")):
        lines = (d / "result.json").read_text().splitlines()
        if lines:
            first, last = json.loads(lines[0]), json.loads(lines[-1])
            out.append({"trial_id": last["trial_id"], "time_total_s": last["time_total_s"],
                        # the first report's wall clock less its time_total_s: when the trial began
                        "began_at": first["timestamp"] - first["time_total_s"],
                        "trainer_seconds": last["trainer_seconds"], "setup_seconds": last["setup_seconds"],
                        "first_report_s": first["time_total_s"], "reports": len(lines),
                        **{k: last.get(k, float("nan")) for k in WAITS}})
    return out


def sweep(args) -> dict:
    cwd = Path(tempfile.mkdtemp(prefix="pgservice-bench-"))
    cmd = ["tune", "--algo", args.algo, "--name", "bench", "--no-progress", "--output", "out.json", "--seed",
           str(args.seed)]
    wall, _ = pgservice(cmd, cwd)
    out = json.loads((cwd / "out.json").read_text())
    trials = trial_times(cwd / "tune_results", "bench")
    return {
        "benchmark": "sweep", "algo": args.algo, "wall_seconds": round(wall, 1),
        "sets": len(out["trials"]), "repetitions": len(out["trials"][0]["repetitions"]),
        "sets_fully_validated": sum(t["solved"] == len(t["repetitions"]) for t in out["trials"]),
        "best": out["best"], "table": [(t["params"], t["solved"], t["mean_validation_return"]) for t in out["trials"]],
        "trial_seconds": [round(t["time_total_s"], 1) for t in trials],
        "trial_overhead_seconds": [round(t["time_total_s"] - t["trainer_seconds"], 2) for t in trials],
        "trial_setup_seconds": [round(t["setup_seconds"], 2) for t in trials],
        "scratch": str(cwd),
    }


def _overhead_sweep(args) -> tuple[float, dict, list[dict]]:
    cwd = Path(tempfile.mkdtemp(prefix="pgservice-bench-"))
    cmd = ["tune", "--algo", args.algo, "--name", "ovh", "--no-progress", "--output", "out.json", "--seed",
           str(args.seed),
           "--num-samples", str(args.num_samples), "--budget", str(args.budget), "--max-concurrent", "1"]
    tune_wall, _ = pgservice(cmd, cwd)
    return tune_wall, json.loads((cwd / "out.json").read_text()), trial_times(cwd / "tune_results", "ovh")


def _overhead_trains(args, sets: list[dict]) -> list[float]:
    cwd = Path(tempfile.mkdtemp(prefix="pgservice-bench-"))
    walls = []
    for i, t in enumerate(sets):
        flags = []
        for k, v in t["params"].items():
            flags += [f"--{k.replace('_', '-')}", str(v)]
        wall, _ = pgservice(["train", "--algo", args.algo, *flags, "--budget", str(args.budget), "--seed",
                             str(args.seed),
                             "--repetitions", str(len(t["repetitions"])), "--no-progress",
                             "--experiment", f"ovh-train-{i}"], cwd)
        walls.append(wall)
    return walls


def overhead(args) -> dict:
    """The sweep against the same sets run by `pgservice train`, --repeat times; from the
    second pair on the order alternates (trains first), so drift on the machine cancels."""
    pairs = []
    sets = None
    for rep in range(args.repeat):
        if rep % 2 == 1 and sets is not None:
            train_walls = _overhead_trains(args, sets)
            tune_wall, out, trials = _overhead_sweep(args)
        else:
            tune_wall, out, trials = _overhead_sweep(args)
            sets = out["trials"]
            train_walls = _overhead_trains(args, sets)
        pairs.append({"tune_wall_seconds": round(tune_wall, 1),
                      "train_walls_seconds": [round(w, 1) for w in train_walls],
                      "train_total_seconds": round(sum(train_walls), 1),
                      "ray_overhead_ratio": round(tune_wall / sum(train_walls) - 1.0, 4),
                      "trial_seconds": [round(t["time_total_s"], 1) for t in trials],
                      "trial_overhead_seconds": [round(t["time_total_s"] - t["trainer_seconds"], 2) for t in trials],
                      "trial_setup_seconds": [round(t["setup_seconds"], 2) for t in trials],
                      "first_report_seconds": [round(t["first_report_s"], 2) for t in trials]})
    ratios = sorted(p["ray_overhead_ratio"] for p in pairs)
    tune_total = sum(p["tune_wall_seconds"] for p in pairs)
    train_total = sum(p["train_total_seconds"] for p in pairs)
    return {
        "benchmark": "overhead", "algo": args.algo, "sets": len(sets), "budget": args.budget, "repeat": args.repeat,
        "ray_overhead_ratio_median": ratios[len(ratios) // 2],
        "ray_overhead_ratio_pooled": round(tune_total / train_total - 1.0, 4),
        "ray_overhead_ratios": [p["ray_overhead_ratio"] for p in pairs],
        "pairs": pairs,
    }


def _scheduler_sweep(args, scheduler: str) -> dict:
    cwd = Path(tempfile.mkdtemp(prefix="pgservice-bench-"))
    cmd = ["tune", "--algo", args.algo, "--name", "sched", "--no-progress", "--output", "out.json", "--seed",
           str(args.seed),
           "--search", args.search, "--num-samples", str(args.num_samples), "--scheduler", scheduler]
    wall, _ = pgservice(cmd, cwd)
    out = json.loads((cwd / "out.json").read_text())
    done = [t for t in out["trials"] if t["status"] == "TERMINATED"]
    return {"scheduler": scheduler, "wall_seconds": round(wall, 1), "trials": len(out["trials"]),
            "stopped": sum(t["status"] == "PRUNED" for t in out["trials"]),
            "stopped_at": sorted(t["pruned_at_episode"] for t in out["trials"] if t["status"] == "PRUNED"),
            "best": out.get("best"), "best_solved": done[0]["solved"] if done else None,
            "best_mean_validation_return": done[0]["mean_validation_return"] if done else None,
            "sets_fully_validated": sum(t["solved"] == len(t["repetitions"]) for t in done), "scratch": str(cwd)}


def scheduler(args) -> dict:
    """The sweep without a scheduler against the same sweep with args.scheduler, --repeat pairs;
    from the second pair on the order alternates."""
    pairs = []
    for rep in range(args.repeat):
        order = ["none", args.scheduler] if rep % 2 == 0 else [args.scheduler, "none"]
        runs = {name: _scheduler_sweep(args, name) for name in order}
        pairs.append({"order": order, "without": runs["none"], "with": runs[args.scheduler],
                      "ratio": round(runs[args.scheduler]["wall_seconds"] / runs["none"]["wall_seconds"], 3)})
    ratios = sorted(p["ratio"] for p in pairs)
    return {"benchmark": "scheduler", "algo": args.algo, "search": args.search, "num_samples": args.num_samples,
            "scheduler": args.scheduler, "repeat": args.repeat, "wall_ratio_median": ratios[len(ratios) // 2],
            "wall_ratios": [p["ratio"] for p in pairs],
            "same_best_set": [p["without"]["best"]["params"] == p["with"]["best"]["params"] for p in pairs],
            "pairs": pairs}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("mode", choices=["sweep", "overhead", "scheduler"])
    ap.add_argument("--algo", default="reinforce", choices=["reinforce", "actor-critic"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--num-samples", type=int, default=None, help="[overhead: 4; scheduler: 10, the default sweep]")
    ap.add_argument("--search", default="random", choices=["random", "optuna"])
    ap.add_argument("--scheduler", default="asha", choices=["asha", "median", "hyperband"])
    ap.add_argument("--budget", type=int, default=3000)
    ap.add_argument("--repeat", type=int, default=1, help="overhead: sweep/train pairs, alternating order")
    args = ap.parse_args()
    if args.num_samples is None:
        args.num_samples = 4 if args.mode == "overhead" else 10
    result = {"sweep": sweep, "overhead": overhead, "scheduler": scheduler}[args.mode](args)
    for k, v in result.items():
        if k != "table":
            print(f"{k:<28} {v}")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
