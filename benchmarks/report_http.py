"""`pgservice report` over HTTP against a base commit (issue 30's "report over HTTP no slower").

    python benchmarks/report_http.py --base 6f59148 --runs 3

Each side runs the default REINFORCE sweep (`tune --algo reinforce`) into its own fresh
`mlflow server --workers 2` (plain, PostgreSQL, proxied artifacts; tests/servers.py), then
`pgservice report` on that sweep `--runs` times, alternating which side goes first. Prints
the sweeps' and the reports' walls, their medians, whether the two reports' `sweep.json`
hold the same numbers (ids and times left out, as benchmarks/e2e.py compares) and whether
the figures built from every repetition's curve are the same files. A JSON line last.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import tracking_load as tl  # noqa: E402
from e2e import _same_shape  # noqa: E402

FIGURES = ("curves_all.png", "validation.png", "histograms.png")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="6f59148")
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    trees = {"base": tl.tree_for(args.base), "new": tl.REPO}
    scratch = Path(tempfile.mkdtemp(prefix="pgservice-report-http-"))
    servers, sweeps = {}, {}
    try:
        for side in ("base", "new"):
            cwd = scratch / side
            cwd.mkdir()
            servers[side] = tl.Server(cwd / "server", "plain", workers=2).start()
            got = tl.pgservice(trees[side], ["tune", "--algo", "reinforce", "--no-progress", "--output", "out.json",
                                             "--tracking-uri", servers[side].uri], cwd)
            sweeps[side] = round(got["wall"], 1)
            print(f"{side} sweep {sweeps[side]} s", flush=True)
        walls: dict[str, list[float]] = {"base": [], "new": []}
        for k in range(args.runs):
            for side in ("base", "new") if k % 2 == 0 else ("new", "base"):
                cwd = scratch / side
                got = tl.pgservice(trees[side], ["report", "--experiment", "pgservice-tune-reinforce", "--tracking-uri",
                                                 servers[side].uri, "--output-dir", str(cwd / f"report{k}")], cwd)
                walls[side].append(round(got["wall"], 1))
                print(f"{k + 1} {side} report {walls[side][-1]} s", flush=True)
    finally:
        for server in servers.values():
            server.stop()
    a, b = scratch / "base" / "report0", scratch / "new" / "report0"
    same_numbers = _same_shape(json.loads((a / "sweep.json").read_text())) == _same_shape(
        json.loads((b / "sweep.json").read_text()))
    same_figures = {name: (a / name).exists() and (b / name).exists() and hashlib.sha256(
        (a / name).read_bytes()).digest() == hashlib.sha256((b / name).read_bytes()).digest() for name in FIGURES}
    med = {side: statistics.median(v) for side, v in walls.items()}
    print(f"report medians: base {med['base']} s, new {med['new']} s (ratio {med['new'] / med['base']:.3f}); "
          f"sweep.json same numbers {same_numbers}; same figures {same_figures}", flush=True)
    print(json.dumps({"benchmark": "report_http", "base": args.base, "sweeps_s": sweeps, "reports_s": walls,
                      "median_s": med, "ratio": round(med["new"] / med["base"], 3), "same_numbers": same_numbers,
                      "same_figures": same_figures, "scratch": str(scratch)}))


if __name__ == "__main__":
    main()
