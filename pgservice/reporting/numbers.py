"""The numbers of a study: per variant or set, beside the report's, and its claims tested."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pandas as pd

from pgservice.tracking.schema import Metric, Tag
from pgservice.tracking.study_runs import Group, metric_column, tag_column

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


def finite_or_none(x) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _finite(runs: pd.DataFrame, metric: str) -> list[float]:
    """A metric's finite values over runs (a column MLflow did not return counts as none)."""
    column = runs.get(metric_column(metric), pd.Series(dtype=float))
    return [v for v in (finite_or_none(x) for x in column) if v is not None]


def group_numbers(g: Group) -> dict[str, Any]:
    reps = g.reps
    status = tag_column(Tag.STATUS)
    solved = reps[reps[status] == "solved"]
    crit = _finite(reps, Metric.CRITERION_EPISODES)
    vals = _finite(solved, Metric.VALIDATION_LAST)
    attempts = _finite(reps, Metric.VALIDATION_ATTEMPTS)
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
        "wall_seconds": finite_or_none(g.trial_run.get(metric_column(Metric.WALL_SECONDS))),
        "failures": {str(k): int(v)
                     for k, v in reps[reps[status] == "failed"][tag_column(Tag.REASON)].value_counts().items()},
        "pruned": int((reps[status] == "pruned").sum()),
        "pruned_at_episode": g.pruned_at,
    }


def compare(ours: dict[str, Any], paper: dict[str, Any]) -> dict[str, Any]:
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
    """The report's claims (its three orderings: bootstrap-only and full AC reach the criterion
    before baseline-only, full AC validates highest), each tested with a one-sided rank test
    and a bootstrap CI."""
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
    if "ac-full" in numbers and "ac-baseline" in numbers:  # the report: full AC converges "like bootstrap only"
        test("ac-full", "ac-baseline", numbers["ac-full"]["criterion_episodes"]["values"],
             numbers["ac-baseline"]["criterion_episodes"]["values"], "less", "episodes to the training criterion",
             "The full actor-critic converges faster than baseline subtraction")
    if "ac-full" in numbers:
        for other in ("ac-bootstrap", "ac-baseline", "reinforce"):
            if other in numbers:
                test("ac-full", other, numbers["ac-full"]["validation_returns"], numbers[other]["validation_returns"],
                     "greater", "final validation return", f"The full actor-critic validates higher than {other}")
    return out
