"""Issue 14's report: the learning-rate study, the readings with their claims (Holm across the
readings), the mean validation return against the report's, and the sweep at the chosen rates.

An ablation-kind study whose cells are named `<variant>.lra<x>[.lrc<y>]` is an lr study,
one whose cells are `<reading>.<variant>` (fidelity.READINGS) a readings study; `pgservice
report` adds these sections to the ablation table for either, and `reproduce-ablation
--study fidelity` writes fidelity.md from all its stages.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from pgservice.engine.config import VARIANTS
from pgservice.reporting.numbers import PAPER_ABLATION, PAPER_SWEEP, claims
from pgservice.strict_json import json_safe
from pgservice.studies import FIXED_READINGS, RATE_RULE, READINGS, choose_rates, lr_of, reading_of
from pgservice.tracking.study_runs import log_files


def holm(pvalues: list[float]) -> list[float]:
    """Holm's step-down adjusted p-values (same order as given)."""
    m = len(pvalues)
    order = sorted(range(m), key=lambda i: pvalues[i])
    adjusted = [0.0] * m
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * pvalues[i]))
        adjusted[i] = running
    return adjusted


def _episodes(num: dict[str, Any], key: str) -> str:
    v = num["criterion_episodes"][key]
    return "-" if v is None else f"{v:.0f}"


def lr_section(numbers: dict[str, dict[str, Any]], out_dir: Path) -> tuple[list[str], dict[str, Any], str | None]:
    """The lr study's table (variant x rates), its figure and RATE_RULE's choice."""
    params = {}
    for name in numbers:
        parsed = lr_of(name)
        if parsed:
            params[name] = {"variant": parsed[0], "lr_actor": parsed[1], "lr_critic": parsed[2]}
    order = sorted(params, key=lambda n: (VARIANTS.index(params[n]["variant"]) if params[n]["variant"] in VARIANTS
                                          else len(VARIANTS), params[n]["lr_actor"], params[n]["lr_critic"] or 0))
    lines = ["## Learning-rate study", "",
             "| variant | lr_actor | lr_critic | validated | mean validation R "
             "| episodes to criterion mean / median / max |",
             "|---|---|---|---|---|---|"]
    for n in order:
        p, num = params[n], numbers[n]
        mv = num["mean_validation_return"]
        critic = "-" if p["lr_critic"] is None else format(p["lr_critic"], "g")
        lines.append(f"| {p['variant']} | {p['lr_actor']:g} | {critic} "
                     f"| {num['validated']}/{num['repetitions']} | {'-' if mv is None else format(mv, '.2f')} | "
                     f"{_episodes(num, 'mean')} / {_episodes(num, 'median')} / {_episodes(num, 'max')} |")
    data: dict[str, Any] = {"cells": {n: {**params[n], **numbers[n]} for n in order}}
    try:
        rates = choose_rates(numbers, params)
    except Exception:  # noqa: BLE001 - no ac-full cell: nothing to choose
        rates = None
    if rates:
        data["chosen"] = rates
        lines += ["", f"Rule, fixed before the claims were looked at: {RATE_RULE}.", "",
                  f"Chosen: actor-critic lr_actor {rates['actor-critic']['lr_actor']:g}, lr_critic "
                  f"{rates['actor-critic']['lr_critic']:g} (cell {rates['cells']['ac-full']['cell']}); REINFORCE "
                  f"lr_actor {rates['reinforce']['lr_actor']:g}."]
        if rates["on_grid_edge"]:
            edges = ", ".join(f"{k} on the {v} edge" for k, v in rates["on_grid_edge"].items())
            lines += ["", f"On the edge of the study's grid: {edges}. Rates beyond it may be faster (the rule "
                          "was fixed on this grid)."]
    order_lines, data["orderings"] = _orderings_along_rates(params, numbers)
    lines += [""] + order_lines
    figure = _lr_figure(params, numbers, out_dir)
    return lines, data, figure


def _orderings_along_rates(params, numbers) -> tuple[list[str], list[dict[str, Any]]]:
    """The report's claims at every (lr_actor, lr_critic) of the study (REINFORCE at the same
    lr_actor): where along the learning-rate axis each ordering holds or flips. Uncorrected
    one-sided p-values: a map, not a test of the claims (the readings test those)."""
    pairs = sorted({(p["lr_actor"], p["lr_critic"]) for p in params.values() if p["lr_critic"] is not None})
    out: list[dict[str, Any]] = []
    for lra, lrc in pairs:
        cell = {p["variant"]: numbers[n] for n, p in params.items()
                if p["lr_actor"] == lra and p["lr_critic"] in (lrc, None)}
        out.append({"lr_actor": lra, "lr_critic": lrc, "claims": claims(cell)})
    keys = _claim_keys(e["claims"] for e in out)
    if not out:
        return [], out
    short = {k: f"{k[1]} {'<' if 'converges' in k[0] else '>'} {k[2]}" for k in keys}
    lines = ["### The report's orderings along the learning rates", "",
             "Each claim at every (lr_actor, lr_critic) of the study: difference of means (episodes to the "
             "criterion, or final validation return) and its one-sided Mann-Whitney p, uncorrected.", "",
             "| lr_actor | lr_critic | " + " | ".join(short[k] for k in keys) + " |", "|---|---|" + "---|" * len(keys)]
    for entry in out:
        by = {_claim_key(c): c for c in entry["claims"]}
        cells = [(f"{by[k]['difference']:+.{0 if 'converges' in k[0] else 1}f} (p {by[k]['p_value']:.2g})"
                  if k in by and "p_value" in by[k] else "-") for k in keys]
        lines.append(f"| {entry['lr_actor']:g} | {entry['lr_critic']:g} | " + " | ".join(cells) + " |")
    lines += [""]
    for k in keys:  # the account: in how many rate pairs each ordering holds, and its range
        found = [c for e in out for c in e["claims"] if _claim_key(c) == k and "p_value" in c]
        if not found:
            continue
        wanted = [c for c in found if (c["difference"] < 0) == ("converges" in k[0])]
        significant = [c for c in found if c["p_value"] < 0.05]
        diffs = [c["difference"] for c in found]
        lines.append(f"- {short[k]}: in the claimed direction at {len(wanted)} of {len(found)} rate pairs, p < 0.05 "
                     f"at {len(significant)}; the difference ranges from {min(diffs):+.1f} to {max(diffs):+.1f}.")
    return lines, out


def _lr_figure(params, numbers, out_dir: Path) -> str | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not params:
        return None
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    styles = {}
    for i, variant in enumerate(VARIANTS):
        for j, lra in enumerate(sorted({p["lr_actor"] for p in params.values()})):
            cells = [n for n, p in params.items() if p["variant"] == variant and p["lr_actor"] == lra]
            if not cells:
                continue
            style = dict(color=colors[i % len(colors)], ls="-" if j == 0 else "--", marker="o")
            styles[(variant, lra)] = style
            label = f"{variant}, lr_actor {lra:g}"
            if variant == "reinforce":
                num = numbers[cells[0]]
                if num["validated"] < num["repetitions"]:
                    label += f" ({num['validated']}/{num['repetitions']})"
                y = numbers[cells[0]]["criterion_episodes"]["mean"]
                if y is not None:
                    axes[0].axhline(y, color=style["color"], ls=style["ls"], lw=1, label=label)
                continue
            cells.sort(key=lambda n: params[n]["lr_critic"])
            x = [params[n]["lr_critic"] for n in cells]
            y = [numbers[n]["criterion_episodes"]["mean"] for n in cells]
            y = [np.nan if v is None else v for v in y]
            axes[0].plot(x, y, label=label, **style)
            v = [numbers[n]["validated"] for n in cells]
            axes[1].plot(x, [numbers[n]["criterion_episodes"]["median"] or np.nan for n in cells], label=label, **style)
            for xi, yi, vi, n in zip(x, y, v, cells):
                if vi < numbers[n]["repetitions"] and np.isfinite(yi):
                    axes[0].annotate(f"{vi}/{numbers[n]['repetitions']}", (xi, yi), fontsize=7)
    critic_rates = [p["lr_critic"] for p in params.values() if p["lr_critic"]] or [1e-3, 1e-2]
    for ax, what in zip(axes, ("mean", "median")):
        ax.set_xscale("log")
        ax.set_xlim(min(critic_rates) / 1.5, max(critic_rates) * 1.5)
        ax.set(xlabel="lr_critic (REINFORCE: horizontal lines, no critic)", title=f"episodes to the criterion ({what})")
    axes[0].set_ylabel("training episodes")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    name = "lr_study.png"
    fig.savefig(out_dir / name, dpi=100)
    plt.close(fig)
    return name


def _claim_key(c: dict[str, Any]) -> tuple[str, str, str]:
    return c["claim"], c["a"], c["b"]


def _claim_keys(groups) -> list[tuple[str, str, str]]:
    """Every claim tested in any of the groups of claims() results, in first-seen order."""
    return list(dict.fromkeys(_claim_key(c) for claims_ in groups for c in claims_))


def readings_section(numbers: dict[str, dict[str, Any]]) -> tuple[list[str], dict[str, Any]]:
    """Each reading's claims (reporting.numbers.claims), Holm-adjusted across the readings,
    and the mean validation return against the report's."""
    by_reading: dict[str, dict[str, dict[str, Any]]] = {}
    for name, num in numbers.items():
        parsed = reading_of(name)
        if parsed:
            by_reading.setdefault(parsed[0], {})[parsed[1]] = num
    tested = {r: claims(nums) for r, nums in by_reading.items()}
    family = [r for r in by_reading if r in FIXED_READINGS]  # Holm's family; the others shown uncorrected
    keys = _claim_keys(tested.values())
    lines = ["## Readings", ""] + [f"- **({r})** {READINGS[r]['words']}." for r in by_reading] + [""]
    header = "| claim | " + " | ".join(f"({r}) diff, p, Holm p" for r in by_reading) + " | verdict |"
    outside = [r for r in by_reading if r not in family]
    lines += ["### The report's claims under each reading", "",
              f"One-sided Mann-Whitney U per reading; Holm's correction across the readings "
              f"({', '.join(f'({r})' for r in family)}), per claim; supported where the Holm-adjusted p < 0.05"
              + (f". ({'), ('.join(outside)}) is outside the family: its p uncorrected, no verdict."
                 if outside else ".")
              + " Difference: episodes to the criterion, or final validation return.", "", header,
              "|" + "---|" * (len(by_reading) + 2)]
    results = []
    for key in keys:
        per = {r: next((c for c in cs if _claim_key(c) == key), None) for r, cs in tested.items()}
        ps = {r: c["p_value"] for r, c in per.items() if c and "p_value" in c and r in family}
        adjusted = dict(zip(ps, holm(list(ps.values()))))
        cells, where = [], []
        for r in by_reading:
            c = per[r]
            if c is None or "p_value" not in c:
                cells.append("not tested")
                continue
            if r not in adjusted:
                cells.append(f"{c['difference']:+.1f}, {c['p_value']:.3g}, -")
                continue
            c["holm_p"] = adjusted[r]
            c["supported_holm"] = adjusted[r] < 0.05
            if c["supported_holm"]:
                where.append(r)
            cells.append(f"{c['difference']:+.1f}, {c['p_value']:.3g}, {adjusted[r]:.3g}")
        verdict = (f"supported under ({'), ('.join(where)})" if where else
                   "not supported under any reading" if adjusted else "not tested (fewer than 2 values)")
        lines.append(f"| {key[0]} ({key[1]} vs {key[2]}) | " + " | ".join(cells) + f" | {verdict} |")
        results.append({"claim": key[0], "a": key[1], "b": key[2], "per_reading": per, "supported_under": where,
                        "tested": bool(adjusted), "holm_family": family})
    lines += ["", "### Mean validation return against the report's", "",
              "| reading | " + " | ".join(v for v in VARIANTS if PAPER_ABLATION[v]["mean_validation_return"]) +
              " | mean gap |", "|---|" + "---|" * 4]
    gaps = {}
    for r, nums in by_reading.items():
        row, diffs = [], []
        for v in VARIANTS:
            paper = PAPER_ABLATION[v]["mean_validation_return"]
            if paper is None:
                continue
            ours = nums.get(v, {}).get("mean_validation_return")
            row.append("-" if ours is None else f"{ours:.2f} ({ours - paper:+.2f})")
            if ours is not None:
                diffs.append(ours - paper)
        gaps[r] = float(np.mean(diffs)) if diffs else None
        lines.append(f"| ({r}) | " + " | ".join(row) + f" | {'-' if gaps[r] is None else format(gaps[r], '+.2f')} |")
    closest = min((r for r in gaps if gaps[r] is not None), key=lambda r: abs(gaps[r]), default=None)
    if closest:
        lines += ["", f"Closest to the report's mean validation returns: reading ({closest}), mean gap "
                      f"{gaps[closest]:+.2f}."]
    lines += ["", "### Validated and episodes to the criterion per reading", "",
              "| reading | " + " | ".join(VARIANTS) + " |", "|---|" + "---|" * len(VARIANTS)]
    for r, nums in by_reading.items():
        lines.append(f"| ({r}) | " + " | ".join(
            (f"{nums[v]['validated']}/{nums[v]['repetitions']}, {_episodes(nums[v], 'mean')}" if v in nums else "-")
            for v in VARIANTS) + " |")
    return lines, {"claims": results, "mean_validation_gap": gaps, "closest_reading": closest,
                   "by_reading": by_reading}


def write_fidelity_report(out_dir: Path, stages: dict[str, Any], rates: dict[str, Any], wall_seconds: float,
                          tracking_uri: str, seeds: dict[str, int]) -> dict[str, Any]:
    """fidelity.md and fidelity.json from the pipeline's stages, logged to each stage's parent run."""
    out_dir.mkdir(parents=True, exist_ok=True)
    lines = ["# pgservice fidelity study (issue 14)", "",
             f"Seeds: the learning-rate study {seeds['lr']}..{seeds['lr'] + seeds['repetitions'] - 1}; the readings "
             f"(and so the chosen rates' confirmation, reading (b)) on fresh seeds {seeds['readings']}.."
             f"{seeds['readings'] + seeds['repetitions'] - 1}.", ""]
    lr_lines, lr_data, figure = lr_section(stages["lr"]["data"]["variants"], out_dir)
    lines += lr_lines + (["", f"![lr study]({figure})"] if figure else [])
    readings = stages["readings"]["data"]["variants"]
    conf = {n: num for n, num in readings.items() if n.startswith("b.")}
    lines += ["", "## The chosen rates on fresh seeds (reading (b): every variant at them)", "",
              "| cell | validated | mean validation R | episodes to criterion mean / median / max |",
              "|---|---|---|---|"]
    for n, num in conf.items():
        mv = num["mean_validation_return"]
        lines.append(f"| {n} | {num['validated']}/{num['repetitions']} | {'-' if mv is None else format(mv, '.2f')} | "
                     f"{_episodes(num, 'mean')} / {_episodes(num, 'median')} / {_episodes(num, 'max')} |")
    read_lines, read_data = readings_section(readings)
    lines += [""] + read_lines
    sweep = stages["sweep"]["data"]
    paper = PAPER_SWEEP["actor-critic"]
    lines += ["", "## The default actor-critic sweep at the chosen rates", "",
              f"Sets that validated every repetition: {sweep.get('sets_fully_validated')} of "
              f"{len(sweep.get('sets', []))}"
              f" (the report: {paper['sets_validated_5_of_5']} of {paper['sets']}); the sweep's own report is in "
              f"{Path(stages['sweep']['dir']).name}/report.md."]
    lines += ["", "## Wall time", "", "| stage | wall s | MLflow run |", "|---|---|---|"]
    for key, st in stages.items():
        lines.append(f"| {key} | {st['wall_seconds']:.0f} | {st['run_id']} |")
    lines.append(f"| all | {wall_seconds:.0f} | |")
    (out_dir / "fidelity.md").write_text("\n".join(lines) + "\n")
    data = json_safe({"rates": rates, "seeds": seeds, "lr": lr_data, "confirm": conf, "readings": read_data,
                      "sweep": {"sets_fully_validated": sweep.get("sets_fully_validated"),
                                "sets": len(sweep.get("sets", [])), "run_id": stages["sweep"]["run_id"]},
                      "wall_seconds": {**{k: st["wall_seconds"] for k, st in stages.items()}, "all": wall_seconds},
                      "runs": {k: st["run_id"] for k, st in stages.items()}})
    (out_dir / "fidelity.json").write_text(json.dumps(data, indent=2))
    files = [out_dir / f for f in ("fidelity.md", "fidelity.json", *([figure] if figure else []))]
    for st in stages.values():
        log_files(tracking_uri, st["run_id"], files, "fidelity")
    return {"dir": str(out_dir), "data": data}
