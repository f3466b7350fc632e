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
from pathlib import Path
from typing import Any

from pgservice.engine.config import REPORT_ENV
from pgservice.reporting.fidelity import lr_section, readings_section
from pgservice.reporting.figures import figures, group_label, study_protocol
from pgservice.reporting.numbers import PAPER_ABLATION, PAPER_SWEEP, claims, compare, finite_or_none, group_numbers
from pgservice.strict_json import json_safe
from pgservice.studies import design_of, reading_of
from pgservice.tracking.schema import Kind, Metric
from pgservice.tracking.study_runs import load_study, log_report, metric_column


def build_report(tracking_uri: str, experiment: str, out_dir: Path, run_id: str | None = None,
                 log: bool = True) -> dict[str, Any]:
    study = load_study(tracking_uri, experiment, run_id)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = figures(study, out_dir)
    numbers = {g.name: group_numbers(g) for g in study.groups}
    parent_id = study.parent["run_id"]
    env = study_protocol(study)[0]
    on_report_env = env == REPORT_ENV  # the report has numbers for CartPole-v1 only
    header = [f"# pgservice report: {study.kind} `{experiment}`", "",
              f"Source: MLflow run `{parent_id}` at `{tracking_uri}`; {len(study.groups)} "
              f"{'variants' if study.kind == Kind.ABLATION else 'sets'}, "
              f"{sum(n['repetitions'] for n in numbers.values())} repetitions.", ""]
    if study.kind == Kind.ABLATION:
        data = {"experiment": experiment, "run_id": parent_id, "variants": {}, "claims": []}
        paper_cols = ["paper R", "Δ R"] if on_report_env else []
        cols = ["variant", "validated", "mean validation R", *paper_cols, "episodes to criterion mean / median / max",
                *(["paper episodes"] if on_report_env else []), "attempts (mean)", "wall s"]
        lines = header + [f"## Ablation (report §3) on {env}", "", "| " + " | ".join(cols) + " |",
                          "|" + "---|" * len(cols)]
        design = design_of(list(numbers))  # an lr study or a readings study (reporting/fidelity.py), or None
        for name, num in numbers.items():
            reading = reading_of(name) if design == "readings" else None
            paper = PAPER_ABLATION.get(reading[1] if reading else name) if on_report_env else None
            cmp = compare(num, paper) if paper else None
            data["variants"][name] = {**num, "paper": paper, "comparison": cmp}
            ce = num["criterion_episodes"]
            paper_count = f" (paper {paper['validated']}/{paper['repetitions']})" if paper else ""
            cells = [name, f"{num['validated']}/{num['repetitions']}{paper_count}",
                     dash_or(num["mean_validation_return"])]
            if on_report_env:
                cells += [dash_or(paper.get("mean_validation_return")) if paper else "-",
                          dash_or(cmp["mean_validation_return"]["difference"], "+.2f") if cmp else "-"]
            cells.append(f"{dash_or(ce['mean'], '.0f')} / {dash_or(ce['median'], '.0f')} / {dash_or(ce['max'], '.0f')}")
            if on_report_env:
                cells.append(str(paper["training_episodes"]) if paper else "-")
            cells += [dash_or(num["validation_attempts_mean"], ".2f"), dash_or(num["wall_seconds"], ".0f")]
            lines.append("| " + " | ".join(cells) + " |")
        if on_report_env and design is None:  # the report's claims are about CartPole-v1
            data["claims"] = claims(numbers)
            lines += ["", "## The report's claims, tested", ""] + [f"- {c['words']}" for c in data["claims"]]
        if design == "lr":
            lr_lines, data["lr"], figure = lr_section(numbers, out_dir)
            lines += [""] + lr_lines
            if figure:
                files["lr study"] = figure
        elif design == "readings":
            read_lines, data["readings"] = readings_section(numbers) if on_report_env else ([], {})
            lines += [""] + read_lines
        json_name = "ablation.json"
    else:
        algo = str(study.parent.get("params.algo", ""))
        paper = PAPER_SWEEP.get(algo) if on_report_env else None
        data = {"experiment": experiment, "run_id": parent_id, "algo": algo, "env": env, "sets": [], "paper": paper}
        title = "## Sweep (report §2.4, Tables 2-3)" if on_report_env else f"## Sweep on {env}"
        lines = header + [title, "",
                          "| # | set | validated | mean validation R | episodes to criterion (mean) | objective |",
                          "|---|---|---|---|---|---|"]
        stopped = []
        for i, g in enumerate(study.groups, 1):
            num = numbers[g.name]
            entry = {"trial_id": g.name, "params": group_label(study, g), **num,
                     "objective": finite_or_none(g.trial_run.get(metric_column(Metric.OBJECTIVE)))}
            if g.pruned_at is not None:
                stopped.append(entry)
                continue
            data["sets"].append(entry)
            lines.append(f"| {i} | {entry['params']} | {num['validated']}/{num['repetitions']} | "
                         f"{dash_or(num['mean_validation_return'])} | "
                         f"{dash_or(num['criterion_episodes']['mean'], '.0f')} | "
                         f"{dash_or(entry['objective'], '.2f')} |")
        full = [s for s in data["sets"] if s["validated"] == s["repetitions"] and s["repetitions"]]
        data["sets_fully_validated"] = len(full)
        data["sets_stopped"] = stopped
        if stopped:
            lines += ["", "### Stopped early by the scheduler", "",
                      f"Neither solved nor failed: the sweep's scheduler stopped these {len(stopped)} sets before "
                      "their repetitions finished the protocol; they are not ranked above.", "",
                      "| set | stopped at episode | validated before | repetitions stopped |", "|---|---|---|---|"]
            lines += [f"| {e['params']} | {e['pruned_at_episode']} | {e['validated']}/{e['repetitions']} | "
                      f"{e['pruned']} |" for e in stopped]
        if paper:
            lines += ["", f"Sets that validated every repetition: {len(full)} of {len(data['sets'])} here"
                      + (f" ({len(stopped)} more sets stopped early)" if stopped else "") + "; the report: "
                      f"{paper['sets_validated_5_of_5']} of {paper['sets']} (5 of 5)."]
        json_name = "sweep.json"
    lines += ["", "## Figures", ""]
    for key, name in files.items():
        lines += [f"### {key}", "", f"![{key}]({name})", ""]
    (out_dir / "report.md").write_text("\n".join(lines) + "\n")
    (out_dir / json_name).write_text(json.dumps(json_safe(data), indent=2))
    if log:
        log_report(tracking_uri, parent_id, out_dir)
    return {"kind": study.kind, "dir": str(out_dir), "json": json_name, "data": json_safe(data), "files": files}


def dash_or(x, fmt: str = ".2f") -> str:
    """x formatted, or '-' when there is no number."""
    return "-" if x is None else format(x, fmt)
