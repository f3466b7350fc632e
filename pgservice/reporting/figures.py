"""The report's figures: training curves with a +-1 sigma band (Figs 2-6), all on one axis, the final
validation returns, and histograms of the validation returns (Figs 7-8: on CartPole-v1 the
non-500 returns, as the report has them; on any other env every return, the threshold marked).
The criterion and the threshold drawn are the study's own (its trials' params)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd

from pgservice.engine.config import REPORT_ENV
from pgservice.tracking.schema import Kind
from pgservice.tracking.study_runs import Group, Study

SMOOTH = 100  # episodes in the rolling mean of the training curves (the criterion's window)
REPORT_SEARCHED = ("sigma", "gamma", "update_every", "depth")  # the report's hyperparameters


def study_protocol(study: Study) -> tuple[str, float, float]:
    """(env, criterion, validation threshold) of a study, from its first trial's params."""
    p = study.groups[0].trial_run if study.groups else pd.Series(dtype=object)

    def number(key: str, default: float) -> float:
        try:
            return float(p.get(f"params.{key}"))
        except (TypeError, ValueError):
            return default

    return str(p.get("params.env") or REPORT_ENV), number("criterion", 485.0), number("validation_threshold", 475.0)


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
    env, criterion, threshold = study_protocol(study)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, g in enumerate(study.groups):
        x, m, s = _band(g.curves)
        fig, ax = plt.subplots(figsize=(7, 4))
        ax.plot(x, m, color=colors[i % len(colors)], label=f"{g.name} (mean of {len(g.curves)})")
        ax.fill_between(x, m - s, m + s, color=colors[i % len(colors)], alpha=0.25, label="±1σ")
        ax.axhline(criterion, color="grey", ls="--", lw=0.8, label=f"criterion {criterion:g}")
        ax.set(xlabel="training episode", ylabel=f"return ({SMOOTH}-episode mean)", title=f"training: {g.name}")
        ax.legend(loc="lower right")
        fig.tight_layout()
        name = f"curve_{file_slug(g.name)}.png"
        fig.savefig(out / name, dpi=100)
        plt.close(fig)
        files[f"curve:{g.name}"] = name
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for i, g in enumerate(study.groups):
        x, m, s = _band(g.curves)
        ax.plot(x, m, color=colors[i % len(colors)], label=group_label(study, g))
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
    ax.axhline(threshold, color="grey", ls="--", lw=0.8, label=f"pass {threshold:g}")
    ax.set_xticks(range(len(study.groups)), [group_label(study, g) for g in study.groups], fontsize=7, rotation=15)
    ax.set(ylabel="final validation mean", title=f"validation returns per repetition ({env})")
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
        total = sum(len(r) for r in g.final_validation)
        if env == REPORT_ENV:  # the report's Figs 7-8: the episodes that fell before 500
            short = (np.concatenate([r[~t] for r, t in zip(g.final_validation, g.final_truncated)])
                     if g.final_validation else np.array([]))
            title = f"{group_label(study, g)}: {short.size} of {total} below 500"
        else:
            short = np.concatenate(g.final_validation) if g.final_validation else np.array([])
            ax.axvline(threshold, color="tab:red", ls="--", lw=1.0)
            title = f"{group_label(study, g)}: {total} episodes, threshold {threshold:g}"
        if short.size:
            ax.hist(short, bins=min(40, max(5, short.size // 3)), color=colors[i % len(colors)])
        ax.set_title(title, fontsize=8)
        ax.set_xlabel("validation return")
    for j in range(n, rows * cols):
        axes[j // cols][j % cols].axis("off")
    fig.tight_layout()
    fig.savefig(out / "histograms.png", dpi=100)
    plt.close(fig)
    files["histograms"] = "histograms.png"
    return files


def group_label(study: Study, g: Group) -> str:
    if study.kind == Kind.ABLATION:
        return g.name
    p = g.trial_run
    try:  # the sweep's searched fields, in the order of its space
        searched = list(json.loads(str(study.parent.get("params.space"))))
    except (TypeError, ValueError):
        searched = list(REPORT_SEARCHED)
    keys = [k for k in searched if f"params.{k}" in p and p[f"params.{k}"] not in (None, "None")]
    return ", ".join(f"{k}={_short(p[f'params.{k}'])}" for k in keys)


def _short(value) -> str:
    """A param for a label: a sampled float to 4 significant digits (the grids' values stay as they are)."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        return str(value)
    return f"{number:.4g}" if "." in str(value) or "e" in str(value).lower() else str(value)


def file_slug(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name)
