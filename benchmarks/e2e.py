"""End-to-end wall time of the commands users run, against a base commit (issue 16).

    python benchmarks/e2e.py --base 663c5b1 --runs 3 [--cases reinforce,actor-critic,ablation,train]

Each case runs as a user runs it, in a fresh scratch directory (the embedded store under it,
a local Ray), `--runs` times on each side, alternating which side goes first; the base runs
from a git worktree of `--base` (made under /tmp if missing) with this checkout's venv. Cases:

- `reinforce`: `pgservice tune --algo reinforce` (the README's main job, 10 sets x 5 reps);
- `actor-critic`: `pgservice tune --algo actor-critic`, on both sides' default space when the
  base's `tune_configs/actor_critic.yaml` is this checkout's; otherwise (a base from before
  the fidelity study's rates, 663c5b1) here through `--space tune_configs/actor_critic_spec.yaml`
  (the base's default space: the same rates);
- `ablation`: `pgservice reproduce-ablation`, the same rule with `tune_configs/ablation.yaml`
  and `--config tune_configs/ablation_spec.yaml`;
- `train`: `pgservice train --algo reinforce --repetitions 20 --budget 2000`, models logged.

Per case: both sides' walls, the median of each and their ratio (new / base), and whether the
results are the same to the last digit in everything but times and ids (the sweep table of
`--output`, the ablation's ablation.json, train's summary), on the fields both sides write
(fields added since the base are listed, not compared; so is the one designed change of a
number since 663c5b1, the objective of a set that never validated: NO_VALIDATION). For the sweeps, the engine's share
of trial-slot time, sum(trainer_seconds) / (wall x trials at a time). Prints a table and a
JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

from sweep import trial_times  # noqa: E402

# Keys whose values are times, ids or paths: everything else must be the same on both sides.
VOLATILE = ("seconds", "wall", "run_id", "trial_id", "node_id", "mlflow", "timestamp", "date", "scratch",
            "command", "registered_model", "space_file")


def _same_shape(value):
    """value with the volatile keys dropped, recursively (dicts, lists)."""
    if isinstance(value, dict):
        return {k: _same_shape(v) for k, v in value.items() if not any(w in k.lower() for w in VOLATILE)}
    if isinstance(value, list):
        return [_same_shape(v) for v in value]
    return value


# The objective of a set none of whose repetitions validated: -1e5 at the base (663c5b1),
# -1e5 + its progress since 3ba4735 (session 7, so that a search can rank such sets). A
# designed change of that one number, listed (known) rather than compared.
NO_VALIDATION = -100000.0


def _known_change(path: str, a, b) -> bool:
    return (path.endswith("/objective") and a == NO_VALIDATION and isinstance(b, float)
            and NO_VALIDATION < b <= NO_VALIDATION + 1000.0)


def same(a, b, path: str = "", one_sided: set | None = None, known: set | None = None) -> bool:
    """a (the base's) == b on the keys both have, recursively. A field added since the base
    is not a difference (its path goes into one_sided); a field the base has and b lacks is."""
    if isinstance(a, dict) and isinstance(b, dict):
        if set(a) - set(b):
            return False
        if one_sided is not None:
            one_sided.update(f"{path}/{k}".split("]", 1)[-1] for k in set(b) - set(a))
        return all(same(a[k], b[k], f"{path}/{k}", one_sided, known) for k in set(a) & set(b))
    if isinstance(a, list) and isinstance(b, list) and path == "/claims" and len(b) > len(a):
        # The report's claims: the new side may state more (session 8 added the full
        # actor-critic's third ordering); each of the base's must be there, word for word.
        rest = list(b)
        for claim in a:
            match = next((i for i, c in enumerate(rest) if same(claim, c)), None)
            if match is None:
                return False
            rest.pop(match)
        if one_sided is not None:
            one_sided.update(f"{path}[+ {c.get('claim', '?')}]" for c in rest)
        return True
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(same(x, y, f"{path}[{i}]", one_sided, known)
                                        for i, (x, y) in enumerate(zip(a, b)))
    if a != b and known is not None and _known_change(path, a, b):
        known.add(path)
        return True
    return a == b


def tree_for(base: str) -> Path:
    sha = subprocess.run(["git", "rev-parse", base], cwd=REPO, capture_output=True, text=True,
                         check=True).stdout.strip()
    tree = Path(tempfile.gettempdir()) / f"pgservice-base-{sha[:10]}"
    if not (tree / "pgservice").is_dir():
        subprocess.run(["git", "worktree", "add", "--detach", str(tree), sha], cwd=REPO, check=True,
                       capture_output=True)
    return tree


def run(tree: Path, args: list[str], cwd: Path) -> float:
    env = {**{k: v for k, v in os.environ.items() if k not in ("MLFLOW_TRACKING_URI", "RAY_ADDRESS", "PYTHONPATH")},
           "PGSERVICE_HOME": str(cwd), "PYTHONPATH": str(tree)}
    started = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pgservice", *args], cwd=cwd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - started
    if proc.returncode != 0:
        sys.exit(f"{tree}: pgservice {' '.join(args)} failed:\n{proc.stderr[-3000:]}")
    return wall


def same_default(base_tree: Path | None, name: str) -> bool:
    """Whether the base's default tune_configs/<name> is this checkout's, byte for byte: then
    both sides run their default (no --space / --config). Otherwise (a base from before the
    fidelity study's rates, 663c5b1) the new side runs the *_spec.yaml file, the base's rates."""
    theirs = base_tree / "tune_configs" / name if base_tree is not None else None
    mine = REPO / "tune_configs" / name
    return theirs is not None and theirs.is_file() and theirs.read_bytes() == mine.read_bytes()


def case(name: str, side: str, tree: Path, tree_base: Path | None = None) -> dict:
    cwd = Path(tempfile.mkdtemp(prefix=f"pgservice-e2e-{name}-{side}-"))
    new = side == "new"
    if name in ("reinforce", "actor-critic"):
        args = ["tune", "--algo", name, "--name", "bench", "--no-progress", "--output", "out.json", "--seed", "0"]
        if name == "actor-critic" and new and not same_default(tree_base, "actor_critic.yaml"):
            args += ["--space", str(REPO / "tune_configs" / "actor_critic_spec.yaml")]
        wall = run(tree, args, cwd)
        out = json.loads((cwd / "out.json").read_text())
        trials = trial_times(cwd / "tune_results", "bench")
        at_once = min(len(trials), os.cpu_count() or 1)
        share = sum(t["trainer_seconds"] for t in trials) / (wall * at_once)
        # Compared set by set: the table is sorted by objective, and the known change below
        # (sets never validated ranked by progress) can reorder the sets tied at -1e5 at the base.
        sets = sorted(_same_shape(out["trials"]), key=lambda t: json.dumps(t["params"], sort_keys=True))
        return {"wall": wall, "engine_share": share, "result": sets, "best": out["best"]["params"],
                "scratch": str(cwd)}
    if name == "ablation":
        args = ["reproduce-ablation", "--name", "bench", "--no-progress", "--output-dir", str(cwd / "report")]
        if new and not same_default(tree_base, "ablation.yaml"):
            args += ["--config", str(REPO / "tune_configs" / "ablation_spec.yaml")]
        wall = run(tree, args, cwd)
        out = json.loads((cwd / "report" / "ablation.json").read_text())
        trials = trial_times(cwd / "tune_results", "bench")
        at_once = min(len(trials), os.cpu_count() or 1)
        share = sum(t["trainer_seconds"] for t in trials) / (wall * at_once) if trials else float("nan")
        return {"wall": wall, "engine_share": share, "result": _same_shape(out), "scratch": str(cwd)}
    if name == "train":
        args = ["train", "--algo", "reinforce", "--repetitions", "20", "--budget", "2000", "--no-progress",
                "--output", "s.json"]
        wall = run(tree, args, cwd)
        out = json.loads((cwd / "s.json").read_text())
        return {"wall": wall, "engine_share": float("nan"), "result": _same_shape(out["repetitions"]),
                "scratch": str(cwd)}
    raise ValueError(name)


def median(xs: list[float]) -> float:
    xs = sorted(xs)
    return xs[len(xs) // 2] if len(xs) % 2 else (xs[len(xs) // 2 - 1] + xs[len(xs) // 2]) / 2


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--base", default="663c5b1")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--cases", default="reinforce,actor-critic,ablation,train")
    args = ap.parse_args()
    trees = {"base": tree_for(args.base), "new": REPO}
    report = {"benchmark": "e2e", "base": args.base, "runs": args.runs, "machine": platform.node(),
              "cpus": os.cpu_count(), "date": time.strftime("%Y-%m-%d"), "cases": {}}
    print(f"{'case':<13} {'run':>3} {'first':>5} {'base s':>8} {'new s':>8} {'ratio':>6} {'share base':>10} "
          f"{'share new':>9} {'same':>5}")
    for name in args.cases.split(","):
        rows = []
        for k in range(args.runs):
            order = ("base", "new") if k % 2 == 0 else ("new", "base")
            got = {side: case(name, side, trees[side], trees["base"]) for side in order}
            added: set[str] = set()
            known: set[str] = set()
            same_results = same(got["base"]["result"], got["new"]["result"], one_sided=added, known=known)
            row = {"first": order[0], "base": round(got["base"]["wall"], 2), "new": round(got["new"]["wall"], 2),
                   "ratio": round(got["new"]["wall"] / got["base"]["wall"], 3),
                   "share_base": round(got["base"]["engine_share"], 3),
                   "share_new": round(got["new"]["engine_share"], 3),
                   "same_results": same_results, "fields_on_one_side": sorted(added),
                   "known_changes": sorted(known), "scratch": {s: got[s]["scratch"] for s in order}}
            rows.append(row)
            print(f"{name:<13} {k + 1:>3} {order[0]:>5} {row['base']:>8} {row['new']:>8} {row['ratio']:>6} "
                  f"{row['share_base']:>10} {row['share_new']:>9} {str(same_results):>5}", flush=True)
        base_m, new_m = median([r["base"] for r in rows]), median([r["new"] for r in rows])
        summary = {"base_median_s": round(base_m, 2), "new_median_s": round(new_m, 2),
                   "ratio_of_medians": round(new_m / base_m, 3), "median_ratio": median([r["ratio"] for r in rows]),
                   "engine_share_new_median": median([r["share_new"] for r in rows]),
                   "engine_share_base_median": median([r["share_base"] for r in rows]),
                   "all_same_results": all(r["same_results"] for r in rows), "runs": rows}
        report["cases"][name] = summary
        print(f"{name:<13} median base {base_m:.1f} s, new {new_m:.1f} s: ratio {new_m / base_m:.3f}; "
              f"engine share new {summary['engine_share_new_median']}; same results {summary['all_same_results']}",
              flush=True)
    print(json.dumps(report))


if __name__ == "__main__":
    main()
