"""Where a command's wall time goes (issue 16: measure first). Three modes, each printing a
table and one JSON line:

    python benchmarks/profile_e2e.py train [--repetitions 20] [--budget 2000] [--runs 1]
    python benchmarks/profile_e2e.py export [--models 10]
    python benchmarks/profile_e2e.py sweep [--algo reinforce]

`train`: `pgservice train --algo reinforce --repetitions R --budget B` as a user runs it (a
fresh process in a scratch directory), with and without `--no-log-models`, beside the bare
imports (`import pgservice.cli, mlflow, torch, gymnasium`) in a fresh process; from the run's
own summary: the trainer's seconds, the tracking cost inside it and the wait for the writer.
`export`: one model logged the way a repetition's end logs it (`log_torch_model`), `--models`
times into a scratch sqlite store, under cProfile: seconds per model and the share of
torch.export, MLflow's model saving and the store's writes. `sweep`: the default sweep
(`--algo ablation`: `reproduce-ablation` on tune_configs/ablation_spec.yaml) with per-trial
figures from Tune's results: the time before the first trial reports (driver and
Ray start-up), each trial's set-up and time outside its trainer (of it: waiting on MLflow
commits, on Tune's reports, on checkpoints), and the engine's share of trial-slot time,
sum(trainer_seconds) / (wall x concurrent trials). `--num-samples N` for a shorter sweep.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from sweep import WAITS, pgservice, timed, trial_times  # noqa: E402 - benchmarks/sweep.py's runners


def train(args) -> dict:
    rows = []
    imports = []
    for run in range(args.runs):
        cwd = Path(tempfile.mkdtemp(prefix="pgservice-prof-"))
        wall, _ = timed([sys.executable, "-c", "import pgservice.cli, mlflow, torch, gymnasium"], cwd)
        imports.append(wall)
        for models in (True, False) if run % 2 == 0 else (False, True):
            out = cwd / f"summary-{models}.json"
            cmd = ["train", "--algo", "reinforce", "--repetitions", str(args.repetitions), "--budget", str(args.budget),
                   "--no-progress", "--output", str(out), "--experiment", f"prof-{models}-{run}"]
            wall, _ = pgservice(cmd + ([] if models else ["--no-log-models"]), cwd)
            s = json.loads(out.read_text())
            rows.append({"run": run, "models": models, "wall": round(wall, 2),
                         "summary_wall": round(s["wall_seconds"], 2),
                         "tracking": round(s.get("tracking_seconds", float("nan")), 2),
                         "solved": sum(r["status"] == "solved" for r in s["repetitions"])})
    print(f"{'models':>7} {'wall s':>8} {'summary wall s':>15} {'tracking s':>11} {'solved':>7}")
    for r in rows:
        print(f"{str(r['models']):>7} {r['wall']:>8} {r['summary_wall']:>15} {r['tracking']:>11} {r['solved']:>7}")
    print(f"bare imports: {', '.join(f'{w:.2f}' for w in imports)} s")
    return {"benchmark": "profile_e2e train", "repetitions": args.repetitions, "budget": args.budget,
            "imports_seconds": [round(w, 2) for w in imports], "runs": rows}


def _cumulative(stats: pstats.Stats, file_end: str, name: str) -> float:
    """Cumulative seconds of the function `name` defined in a file ending with file_end."""
    return sum(v[3] for (file, _, fn), v in stats.stats.items() if fn == name and file.endswith(file_end))


def export(args) -> dict:
    import mlflow
    import torch

    from pgservice.tracking.artifacts import log_torch_model
    from pgservice.tracking.store import ensure_experiment

    cwd = Path(tempfile.mkdtemp(prefix="pgservice-prof-"))
    (cwd / "mlruns").mkdir()
    uri = f"sqlite:///{cwd / 'mlruns' / 'mlflow.db'}"
    experiment_id = ensure_experiment(uri, "prof-export")
    # CartPole's actor as the engine exports it: [W (in, out), b (1, out)] per layer
    gen = torch.Generator().manual_seed(0)
    tensors = [torch.randn(4, 64, generator=gen), torch.randn(1, 64, generator=gen),
               torch.randn(64, 2, generator=gen), torch.randn(1, 2, generator=gen)]
    runs = [mlflow.MlflowClient(uri).create_run(experiment_id).info.run_id for _ in range(args.models + 1)]
    log_torch_model(uri, runs[0], "actor", tensors, True)  # warm: imports, first store writes
    prof = cProfile.Profile()
    started = time.perf_counter()
    prof.enable()
    for run_id in runs[1:]:
        log_torch_model(uri, run_id, "actor", tensors, True)
    prof.disable()
    per_model = (time.perf_counter() - started) / max(1, len(runs) - 1)
    stats = pstats.Stats(prof)
    n = max(1, len(runs) - 1)
    export_s = _cumulative(stats, "torch/export/__init__.py", "export") / n
    save_s = _cumulative(stats, "mlflow/pytorch/__init__.py", "save_model") / n
    validate_s = _cumulative(stats, "mlflow/models/utils.py", "_validate_serving_input") / n
    log_model_s = _cumulative(stats, "mlflow/pytorch/__init__.py", "log_model") / n
    parts = {
        "torch.export (in save_model)": export_s,
        "save_model: the rest (files, env)": save_s - export_s,
        "input example replayed (validation)": validate_s,
        "log_model: the rest (uploads, store)": log_model_s - save_s - validate_s,
        "outside log_model (logged model, links)": per_model - log_model_s,
    }
    print(f"per model: {per_model:.3f} s (after one warm-up, {len(runs) - 1} models)")
    for k, v in parts.items():
        print(f"  {k:<40} {v:.3f} s  ({100 * v / per_model:.0f} %)")
    top = sorted(stats.stats.items(), key=lambda kv: -kv[1][3])[:25]
    print("top cumulative:")
    for (file, line, name), (_, _, _, cum, _) in top:
        print(f"  {cum / max(1, len(runs) - 1):7.3f} s  {Path(file).name}:{line} {name}")
    return {"benchmark": "profile_e2e export", "models": len(runs) - 1, "torch": torch.__version__,
            "mlflow": mlflow.__version__, "seconds_per_model": round(per_model, 4),
            "parts_seconds_per_model": {k: round(v, 4) for k, v in parts.items()}}


def sweep(args) -> dict:
    cwd = Path(tempfile.mkdtemp(prefix="pgservice-prof-"))
    started = time.time()
    if args.algo == "ablation":  # reproduce-ablation, on the plan e2e.py times (SPEC.md's rates)
        command = ["reproduce-ablation", "--config", str(REPO / "tune_configs" / "ablation_spec.yaml"), "--name",
                   "prof", "--no-progress", "--output-dir", str(cwd / "report")]
    else:
        extra = ["--num-samples", str(args.num_samples)] if args.num_samples else []
        command = ["tune", "--algo", args.algo, "--name", "prof", "--no-progress", "--output", "out.json", *extra]
    wall, _ = pgservice(command, cwd)
    trials = [{"trial": t["trial_id"], "began_s": round(t["began_at"] - started, 2),
               "total_s": round(t["time_total_s"], 2),
               "trainer_s": round(t["trainer_seconds"], 2), "setup_s": round(t["setup_seconds"], 2),
               "outside_trainer_s": round(t["time_total_s"] - t["trainer_seconds"], 2),
               **{k: round(t[k], 2) for k in WAITS}}
              for t in trial_times(cwd / "tune_results", "prof")]
    concurrent = min(len(trials), os.cpu_count() or 1)
    share = sum(t["trainer_s"] for t in trials) / (wall * concurrent)
    print(f"{'trial':<14} {'began s':>8} {'total s':>8} {'trainer s':>10} {'setup s':>8} {'outside s':>10} "
          f"{'commits s':>10} {'reports s':>10} {'ckpts s':>8}")
    for t in trials:
        print(f"{t['trial']:<14} {t['began_s']:>8} {t['total_s']:>8} {t['trainer_s']:>10} {t['setup_s']:>8} "
              f"{t['outside_trainer_s']:>10} {t['commit_seconds']:>10} {t['tune_report_seconds']:>10} "
              f"{t['checkpoint_seconds']:>8}")
    first = min((t["began_s"] for t in trials), default=float("nan"))
    print(f"wall {wall:.1f} s; first trial began at {first:.1f} s; engine share of trial-slot time "
          f"{100 * share:.1f} % ({concurrent} at a time)")
    slots = slot_seconds(trials, wall, concurrent)
    print("trial-slot seconds (began/ended from Tune's whole-second timestamps: each +-1 s):")
    for part, seconds in slots.items():
        print(f"  {part:<52} {seconds:8.1f}  {100 * seconds / slots['all slots (wall x trials at a time)']:5.1f} %")
    return {"benchmark": "profile_e2e sweep", "algo": args.algo, "wall_seconds": round(wall, 2),
            "first_trial_began_s": first, "concurrent": concurrent, "engine_share": round(share, 4),
            "slot_seconds": {k: round(v, 2) for k, v in slots.items()}, "trials": trials}


def slot_seconds(trials: list[dict], wall: float, concurrent: int) -> dict[str, float]:
    """Where the trial slots' time went: the trainers, the trials' own time outside them, and
    the time no trial held a slot: before the first trials began (Ray's and the driver's
    start), after the last ones ended (the tail, one slot idle while the last trial runs,
    and the driver's end), and between trials."""
    total = wall * concurrent
    began = sorted(t["began_s"] for t in trials)
    ended = sorted(t["began_s"] + t["total_s"] for t in trials)
    before = sum(min(b, wall) for b in began[:concurrent])
    after = sum(max(0.0, wall - e) for e in ended[-concurrent:])
    engine = sum(t["trainer_s"] for t in trials)
    inside = sum(t["total_s"] for t in trials)
    return {"all slots (wall x trials at a time)": total, "trainers (engine)": engine,
            "in trials, outside the trainer": inside - engine, "before the first trials": before,
            "after the last trials (tail and the driver's end)": after,
            "between trials": total - inside - before - after}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("mode", choices=["train", "export", "sweep"])
    ap.add_argument("--repetitions", type=int, default=20)
    ap.add_argument("--budget", type=int, default=2000)
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--models", type=int, default=10)
    ap.add_argument("--num-samples", type=int, default=None, help="sweep: sets (default: the sweep's own)")
    ap.add_argument("--algo", default="reinforce", choices=["reinforce", "actor-critic", "ablation"],
                    help="sweep: the sweep of this algorithm, or (ablation) reproduce-ablation")
    args = ap.parse_args()
    result = {"train": train, "export": export, "sweep": sweep}[args.mode](args)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
