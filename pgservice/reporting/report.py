"""`pgservice report`: the report's tables and figures, rebuilt from MLflow, beside its numbers.

Everything is read back through MLflow (`mlflow.search_runs` into pandas, metric histories,
artifacts downloaded through the client), so a report builds the same against the embedded
store or a remote tracking server. Output, in one directory and logged to the study's
parent run under `report/`:

- report.md: the tables, the claims tested in words, the figures embedded;
- PNG figures: per group the smoothed training return with a +-1 sigma band over
  repetitions (Figs 3-6; Fig. 2 for a sweep's sets), all groups on one axis, the final
  validation returns, and histograms of the non-500 validation returns (Figs 7-8);
- ablation.json or sweep.json: every number in the tables.
"""

from __future__ import annotations

import json
import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pgservice.engine.config import ConfigError
from pgservice.strict_json import json_safe

SMOOTH = 100  # episodes in the rolling mean of the training curves (the criterion's window)

# SPEC.md, "The report's numbers, to compare against".
PAPER_ABLATION: dict[str, dict[str, Any]] = {
    "reinforce": {"validated": 18, "repetitions": 20, "mean_validation_return": 486.16,
                  "training_episodes": "17 of 18 within ~6500"},
    "ac-baseline": {"validated": 20, "repetitions": 20, "mean_validation_return": None,
                    "training_episodes": "all < 3000", "note": "validation 'similar to REINFORCE'"},
    "ac-bootstrap": {"validated": 20, "repetitions": 20, "mean_validation_return": 489.18,
                     "training_episodes": "~500 fewer than baseline only"},
    "ac-full": {"validated": 20, "repetitions": 20, "mean_validation_return": 489.75,
                "training_episodes": "like bootstrap only"},
}
PAPER_SWEEP = {
    "reinforce": {"sets_validated_5_of_5": 4, "sets": 10, "mean_validation_returns": [492.44, 486.58, 487.73, 487.71]},
    "actor-critic": {"sets_validated_5_of_5": 9, "sets": 10, "mean_validation_return_range": [483.25, 488.88]},
}


@dataclass
class Group:
    """One variant (ablation) or one hyperparameter set (sweep) with its repetitions."""

    name: str
    trial_run: pd.Series
    reps: pd.DataFrame
    curves: list[np.ndarray] = field(default_factory=list)
    final_validation: list[np.ndarray] = field(default_factory=list)
    final_truncated: list[np.ndarray] = field(default_factory=list)


@dataclass
class Study:
    kind: str  # "ablation" | "sweep"
    experiment: str
    tracking_uri: str
    parent: pd.Series
    groups: list[Group]


def load_study(tracking_uri: str, experiment: str, run_id: str | None = None) -> Study:
    """Read a sweep or ablation (the newest in the experiment unless run_id) from MLflow."""
    import mlflow
    from mlflow import MlflowClient

    mlflow.set_tracking_uri(tracking_uri)
    client = MlflowClient(tracking_uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        raise ConfigError(f"--experiment: no MLflow experiment named {experiment!r} at {tracking_uri}")
    found = [mlflow.search_runs([exp.experiment_id], filter_string=f"tags.`pgservice.kind` = '{kind}'")
             for kind in ("sweep", "ablation")]
    found = [f for f in found if not f.empty]
    parents = (pd.concat(found).sort_values("start_time", ascending=False) if found
               else pd.DataFrame(columns=["run_id"]))
    if run_id:
        parents = parents[parents["run_id"] == run_id]
    if parents.empty:
        what = f"run {run_id}" if run_id else "sweep or ablation run"
        raise ConfigError(f"--experiment: {experiment!r} has no {what} to report on")
    parent = parents.iloc[0]
    sweep_id = parent["run_id"]
    runs = mlflow.search_runs([exp.experiment_id], filter_string=f"tags.`pgservice.sweep` = '{sweep_id}'",
                              max_results=100000)
    kind = parent["tags.pgservice.kind"]
    if "tags.pgservice.orphaned" in runs:  # a killed driver's trial the resumed sweep left out
        runs = runs[runs["tags.pgservice.orphaned"].isna()]
    trials = runs[runs["tags.pgservice.kind"] == "trial"]
    reps = runs[runs["tags.pgservice.kind"] == "repetition"]
    groups = []
    for _, trial in trials.iterrows():
        name = trial.get("tags.variant") if kind == "ablation" else trial.get("tags.trial_id")
        mine = reps[reps["tags.mlflow.parentRunId"] == trial["run_id"]].copy()
        mine["_order"] = mine["tags.repetition"].astype(int)
        groups.append(Group(str(name), trial, mine.sort_values("_order")))
    if kind == "ablation":
        order = list(PAPER_ABLATION)
        groups.sort(key=lambda g: order.index(g.name) if g.name in order else len(order))
    else:
        groups.sort(key=lambda g: -float(g.trial_run.get("metrics.objective", -1e18) or -1e18))
    with tempfile.TemporaryDirectory() as tmp:
        for g in groups:
            for _, rep in g.reps.iterrows():
                rid = rep["run_id"]
                hist = client.get_metric_history(rid, "train_return")
                g.curves.append(np.array([m.value for m in sorted(hist, key=lambda m: m.step)]))
                attempts = rep.get("metrics.validation_attempts")
                if attempts and attempts == attempts and attempts >= 1:
                    path = client.download_artifacts(rid, f"validation/attempt_{int(attempts)}.json", tmp)
                    data = json.loads(Path(path).read_text())
                    g.final_validation.append(np.array(data["returns"], dtype=float))
                    g.final_truncated.append(np.array(data["truncated"], dtype=bool))
    return Study(kind, experiment, tracking_uri, parent, groups)


# -- numbers ------------------------------------------------------------------------------


def _num(x) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def group_numbers(g: Group) -> dict[str, Any]:
    reps = g.reps
    solved = reps[reps["tags.status"] == "solved"]
    crit = [c for c in (_num(v) for v in reps.get("metrics.criterion_episodes", pd.Series(dtype=float))) if c is not None]
    vals = [v for v in (_num(x) for x in solved.get("metrics.validation_last", pd.Series(dtype=float))) if v is not None]
    attempts = [a for a in (_num(x) for x in reps.get("metrics.validation_attempts", pd.Series(dtype=float))) if a is not None]
    return {
        "repetitions": int(len(reps)),
        "validated": int(len(solved)),
        "mean_validation_return": float(np.mean(vals)) if vals else None,
        "validation_returns": vals,
        "criterion_reached": len(crit),
        "criterion_episodes": {
            "mean": float(np.mean(crit)) if crit else None,
            "median": float(np.median(crit)) if crit else None,
            "max": float(np.max(crit)) if crit else None,
            "values": crit,
        },
        "validation_attempts_mean": float(np.mean(attempts)) if attempts else None,
        "wall_seconds": _num(g.trial_run.get("metrics.wall_seconds")),
        "failures": {str(k): int(v) for k, v in reps[reps["tags.status"] != "solved"]["tags.reason"].value_counts().items()},
    }


def _compare(ours: dict[str, Any], paper: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    n, pn = ours["repetitions"], paper["repetitions"]
    out["validated_fraction"] = {"ours": ours["validated"] / n if n else None, "paper": paper["validated"] / pn,
                                 "difference": (ours["validated"] / n - paper["validated"] / pn) if n else None}
    pm, om = paper.get("mean_validation_return"), ours["mean_validation_return"]
    out["mean_validation_return"] = {"ours": om, "paper": pm,
                                     "difference": (om - pm) if (om is not None and pm is not None) else None}
    out["training_episodes"] = {"ours_mean": ours["criterion_episodes"]["mean"], "paper": paper["training_episodes"]}
    return out


def claims(numbers: dict[str, dict[str, Any]], seed: int = 0) -> list[dict[str, Any]]:
    """The report's two claims, each tested with a rank test and a bootstrap CI."""
    from scipy import stats

    out = []

    def test(a_name, b_name, a, b, alternative, what, claim):
        entry = {"claim": claim, "a": a_name, "b": b_name, "metric": what, "n_a": len(a), "n_b": len(b)}
        if len(a) < 2 or len(b) < 2:
            entry["verdict"] = "not tested"
            entry["words"] = f"{claim}: not enough repetitions to test ({len(a)} and {len(b)} values)."
            out.append(entry)
            return
        u = stats.mannwhitneyu(a, b, alternative=alternative)
        rng = np.random.default_rng(seed)
        ci = stats.bootstrap((np.asarray(a), np.asarray(b)), lambda x, y, axis=-1: np.mean(x, axis) - np.mean(y, axis),
                             n_resamples=2000, confidence_level=0.95, method="percentile", random_state=rng,
                             vectorized=True)
        diff = float(np.mean(a) - np.mean(b))
        lo, hi = float(ci.confidence_interval.low), float(ci.confidence_interval.high)
        supported = u.pvalue < 0.05
        entry.update({"mean_a": float(np.mean(a)), "mean_b": float(np.mean(b)), "difference": diff,
                      "ci95": [lo, hi], "mann_whitney_u": float(u.statistic), "p_value": float(u.pvalue),
                      "alternative": alternative, "verdict": "supported" if supported else "not supported"})
        entry["words"] = (
            f"{claim}: {a_name} {what} averaged {np.mean(a):.1f} against {np.mean(b):.1f} for {b_name} "
            f"(difference {diff:+.1f}, 95% bootstrap CI [{lo:+.1f}, {hi:+.1f}]; one-sided Mann-Whitney U "
            f"p = {u.pvalue:.3g}, n = {len(a)} and {len(b)}): "
            + ("supported at the 5% level." if supported else "not supported at the 5% level.")
        )
        out.append(entry)

    if "ac-bootstrap" in numbers and "ac-baseline" in numbers:
        test("ac-bootstrap", "ac-baseline", numbers["ac-bootstrap"]["criterion_episodes"]["values"],
             numbers["ac-baseline"]["criterion_episodes"]["values"], "less", "episodes to the training criterion",
             "Bootstrapping converges faster than baseline subtraction")
    if "ac-full" in numbers:
        for other in ("ac-bootstrap", "ac-baseline", "reinforce"):
            if other in numbers:
                test("ac-full", other, numbers["ac-full"]["validation_returns"], numbers[other]["validation_returns"],
                     "greater", "final validation return", f"The full actor-critic validates higher than {other}")
    return out


# -- figures ------------------------------------------------------------------------------


def _band(curves: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and std over the repetitions still training at each episode of smoothed curves."""
    smoothed = [pd.Series(c).rolling(SMOOTH, min_periods=1).mean().to_numpy() for c in curves if len(c)]
    length = max((len(s) for s in smoothed), default=0)
    grid = np.full((len(smoothed), length), np.nan)
    for i, s in enumerate(smoothed):
        grid[i, : len(s)] = s
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            mean, std = np.nanmean(grid, 0), np.nanstd(grid, 0)
    return np.arange(length), mean, std


def figures(study: Study, out: Path) -> dict[str, str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files: dict[str, str] = {}
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, g in enumerate(study.groups):
        x, m, s = _band(g.curves)
        fig, ax = plt.subplots(figsize=(7, 4))
        ax.plot(x, m, color=colors[i % len(colors)], label=f"{g.name} (mean of {len(g.curves)})")
        ax.fill_between(x, m - s, m + s, color=colors[i % len(colors)], alpha=0.25, label="±1σ")
        ax.axhline(485, color="grey", ls="--", lw=0.8, label="criterion 485")
        ax.set(xlabel="training episode", ylabel=f"return ({SMOOTH}-episode mean)", title=f"training: {g.name}")
        ax.legend(loc="lower right")
        fig.tight_layout()
        name = f"curve_{_slug(g.name)}.png"
        fig.savefig(out / name, dpi=100)
        plt.close(fig)
        files[f"curve:{g.name}"] = name
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for i, g in enumerate(study.groups):
        x, m, s = _band(g.curves)
        ax.plot(x, m, color=colors[i % len(colors)], label=_label(study, g))
        ax.fill_between(x, m - s, m + s, color=colors[i % len(colors)], alpha=0.15)
    ax.set(xlabel="training episode", ylabel=f"return ({SMOOTH}-episode mean)", title="all on one axis")
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(out / "curves_all.png", dpi=100)
    plt.close(fig)
    files["curves_all"] = "curves_all.png"

    fig, ax = plt.subplots(figsize=(8, 4))
    data = [[float(v.mean()) for v in g.final_validation] for g in study.groups]
    for i, vals in enumerate(data):
        ax.scatter(np.full(len(vals), i) + np.linspace(-0.15, 0.15, max(len(vals), 1))[: len(vals)], vals,
                   color=colors[i % len(colors)], s=18)
        if vals:
            ax.hlines(np.mean(vals), i - 0.3, i + 0.3, color="black", lw=1.5)
    ax.axhline(475, color="grey", ls="--", lw=0.8, label="pass 475")
    ax.set_xticks(range(len(study.groups)), [_label(study, g) for g in study.groups], fontsize=7, rotation=15)
    ax.set(ylabel="final validation mean (1000 episodes)", title="validation returns per repetition")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "validation.png", dpi=100)
    plt.close(fig)
    files["validation"] = "validation.png"

    n = len(study.groups)
    cols = min(n, 2) or 1
    rows = max(1, math.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 3 * rows), squeeze=False)
    for i, g in enumerate(study.groups):
        ax = axes[i // cols][i % cols]
        short = np.concatenate([r[~t] for r, t in zip(g.final_validation, g.final_truncated)]) if g.final_validation else np.array([])
        total = sum(len(r) for r in g.final_validation)
        if short.size:
            ax.hist(short, bins=min(40, max(5, short.size // 3)), color=colors[i % len(colors)])
        ax.set_title(f"{_label(study, g)}: {short.size} of {total} below 500", fontsize=8)
        ax.set_xlabel("validation return")
    for j in range(n, rows * cols):
        axes[j // cols][j % cols].axis("off")
    fig.tight_layout()
    fig.savefig(out / "histograms.png", dpi=100)
    plt.close(fig)
    files["histograms"] = "histograms.png"
    return files


def _label(study: Study, g: Group) -> str:
    if study.kind == "ablation":
        return g.name
    p = g.trial_run
    keys = [k for k in ("sigma", "gamma", "update_every", "depth") if f"params.{k}" in p and p[f"params.{k}"] not in (None, "None")]
    return ", ".join(f"{k}={p[f'params.{k}']}" for k in keys)


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name)


# -- the report ---------------------------------------------------------------------------


def build_report(tracking_uri: str, experiment: str, out_dir: Path, run_id: str | None = None,
                 log: bool = True) -> dict[str, Any]:
    study = load_study(tracking_uri, experiment, run_id)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = figures(study, out_dir)
    numbers = {g.name: group_numbers(g) for g in study.groups}
    parent_id = study.parent["run_id"]
    header = [f"# pgservice report: {study.kind} `{experiment}`", "",
              f"Source: MLflow run `{parent_id}` at `{tracking_uri}`; {len(study.groups)} "
              f"{'variants' if study.kind == 'ablation' else 'sets'}, "
              f"{sum(n['repetitions'] for n in numbers.values())} repetitions.", ""]
    if study.kind == "ablation":
        data = {"experiment": experiment, "run_id": parent_id, "variants": {}, "claims": []}
        lines = header + ["## Ablation (report §3)", "",
                          "| variant | validated | mean validation R | paper R | Δ R | episodes to criterion mean / median / max "
                          "| paper episodes | attempts (mean) | wall s |", "|---|---|---|---|---|---|---|---|---|"]
        for name, num in numbers.items():
            paper = PAPER_ABLATION.get(name)
            cmp = _compare(num, paper) if paper else None
            data["variants"][name] = {**num, "paper": paper, "comparison": cmp}
            ce = num["criterion_episodes"]
            paper_count = f" (paper {paper['validated']}/{paper['repetitions']})" if paper else ""
            lines.append(
                f"| {name} | {num['validated']}/{num['repetitions']}{paper_count} | {_f(num['mean_validation_return'])} "
                f"| {_f(paper.get('mean_validation_return')) if paper else '-'} "
                f"| {_f(cmp['mean_validation_return']['difference'], '+.2f') if cmp else '-'} "
                f"| {_f(ce['mean'], '.0f')} / {_f(ce['median'], '.0f')} / {_f(ce['max'], '.0f')} "
                f"| {paper['training_episodes'] if paper else '-'} | {_f(num['validation_attempts_mean'], '.2f')} "
                f"| {_f(num['wall_seconds'], '.0f')} |")
        data["claims"] = claims(numbers)
        lines += ["", "## The report's claims, tested", ""] + [f"- {c['words']}" for c in data["claims"]]
        json_name = "ablation.json"
    else:
        algo = str(study.parent.get("params.algo", ""))
        data = {"experiment": experiment, "run_id": parent_id, "algo": algo, "sets": [], "paper": PAPER_SWEEP.get(algo)}
        lines = header + ["## Sweep (report §2.4, Tables 2-3)", "",
                          "| # | set | validated | mean validation R | episodes to criterion (mean) | objective |",
                          "|---|---|---|---|---|---|"]
        for i, g in enumerate(study.groups, 1):
            num = numbers[g.name]
            entry = {"trial_id": g.name, "params": _label(study, g), **num,
                     "objective": _num(g.trial_run.get("metrics.objective"))}
            data["sets"].append(entry)
            lines.append(f"| {i} | {entry['params']} | {num['validated']}/{num['repetitions']} | "
                         f"{_f(num['mean_validation_return'])} | {_f(num['criterion_episodes']['mean'], '.0f')} | "
                         f"{_f(entry['objective'], '.2f')} |")
        full = [s for s in data["sets"] if s["validated"] == s["repetitions"] and s["repetitions"]]
        data["sets_fully_validated"] = len(full)
        paper = PAPER_SWEEP.get(algo)
        if paper:
            lines += ["", f"Sets that validated every repetition: {len(full)} of {len(data['sets'])} here; the report: "
                      f"{paper['sets_validated_5_of_5']} of {paper['sets']} (5 of 5)."]
        json_name = "sweep.json"
    lines += ["", "## Figures", ""]
    for key, name in files.items():
        lines += [f"### {key}", "", f"![{key}]({name})", ""]
    (out_dir / "report.md").write_text("\n".join(lines) + "\n")
    (out_dir / json_name).write_text(json.dumps(json_safe(data), indent=2))
    if log:
        from mlflow import MlflowClient

        MlflowClient(tracking_uri).log_artifacts(parent_id, str(out_dir), "report")
    return {"kind": study.kind, "dir": str(out_dir), "json": json_name, "data": json_safe(data), "files": files}


def _f(x, fmt: str = ".2f") -> str:
    return "-" if x is None else format(x, fmt)
