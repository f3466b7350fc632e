"""Cluster benchmarks on this machine, over loopback (no Docker needed).

    python benchmarks/cluster.py nodes      # trials/minute: one Ray node of 2 CPUs vs two nodes of 1 CPU
    python benchmarks/cluster.py tracking   # `pgservice train` into the embedded store vs an MLflow server
    python benchmarks/cluster.py tracking --cost [--base 6f59148] [--runs 3] [--modes plain,auth]

`nodes` starts the Ray nodes with `ray start` (token auth, 127.0.0.1), runs the same small
sweep against each topology with `pgservice tune --address`, and reports trials per minute.
`tracking` runs the same `pgservice train` into the embedded sqlite store and into an
`mlflow server` backed by a fresh PostgreSQL database on this machine, and compares wall
time and the time the trainer waited for its tracking writer. `tracking --cost` is
benchmarks/tracking_load.py's `cost`: the server's CPU (MLflow and PostgreSQL), per 1000
episodes, split into the metric path and the floor, metric rows and store bytes of
`pgservice train --repetitions 20 --budget 2000`, without and with MLflow's basic-auth app,
against a base commit. Prints a table and JSON.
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

import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.servers import MlflowServer, PostgresDatabase, RayCluster  # noqa: E402

SPACE = {
    "algo": "reinforce",
    "fixed": {"budget": 1000},
    "space": {"sigma": {"grid": [0.03, 0.0449, 0.0671, 0.1003, 0.15]}, "update_every": {"grid": [10, 15, 20]}},
}


def pgservice(args: list[str], cwd: Path, env: dict | None = None) -> tuple[float, str]:
    full = {**{k: v for k, v in os.environ.items() if k not in ("MLFLOW_TRACKING_URI", "RAY_ADDRESS")},
            "PGSERVICE_HOME": str(cwd), **(env or {})}
    started = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pgservice", *args], cwd=cwd, env=full, capture_output=True, text=True)
    wall = time.perf_counter() - started
    if proc.returncode != 0:
        sys.exit(f"pgservice {' '.join(args)} failed:\n{proc.stderr[-3000:]}")
    return wall, proc.stdout


def nodes(args) -> dict:
    out = {}
    for label, layout in (("one_node_2cpu", [2]), ("two_nodes_1cpu", [1, 1])):
        cwd = Path(tempfile.mkdtemp(prefix="pgservice-cluster-"))
        (cwd / "space.yaml").write_text(yaml.safe_dump(SPACE))
        cluster = RayCluster(cwd)
        try:
            cluster.start_head(cpus=layout[0])
            for cpus in layout[1:]:
                cluster.add_worker(cpus=cpus)
            env = {k: cluster.env[k] for k in ("RAY_AUTH_MODE", "RAY_AUTH_TOKEN")}
            wall, _ = pgservice(["tune", "--algo", "reinforce", "--space", "space.yaml", "--num-samples",
                                 str(args.num_samples), "--repetitions", "2", "--address", cluster.address,
                                 "--max-concurrent", "2", "--no-progress", "--no-log-models", "--name", label,
                                 "--output", "out.json"], cwd, env)
        finally:
            cluster.stop()
        result = json.loads((cwd / "out.json").read_text())
        nodes_used = {t["node_id"] for t in result["trials"]}
        out[label] = {"wall_seconds": round(wall, 1), "trials": len(result["trials"]),
                      "trials_per_minute": round(len(result["trials"]) / wall * 60, 2), "nodes_used": len(nodes_used)}
    out["two_vs_one"] = round(out["two_nodes_1cpu"]["trials_per_minute"] / out["one_node_2cpu"]["trials_per_minute"], 3)
    return out


def tracking(args) -> dict:
    cwd = Path(tempfile.mkdtemp(prefix="pgservice-tracking-"))
    cmd = ["train", "--algo", "actor-critic", "--repetitions", "5", "--budget", str(args.budget), "--no-progress",
           "--output"]
    runs = {}
    wall, _ = pgservice([*cmd, "embedded.json"], cwd)
    runs["embedded_sqlite"] = (wall, json.loads((cwd / "embedded.json").read_text()))
    db = PostgresDatabase("pgservice_bench").create()
    server = MlflowServer(db.uri, cwd / "artifacts", cwd / "server.log")
    try:
        server.start()
        wall, _ = pgservice([*cmd, "http.json", "--tracking-uri", server.uri], cwd)
        runs["http_server_postgres"] = (wall, json.loads((cwd / "http.json").read_text()))
    finally:
        server.stop()
        db.drop()
    out = {}
    for name, (wall, summary) in runs.items():
        out[name] = {"wall_seconds": round(wall, 1), "run_wall_seconds": round(summary["wall_seconds"], 1),
                     "tracking_seconds": round(summary["tracking_seconds"], 2),
                     "episodes": sum(r["train_episodes"] for r in summary["repetitions"])}
    out["http_vs_embedded_wall"] = round(out["http_server_postgres"]["run_wall_seconds"]
                                         / out["embedded_sqlite"]["run_wall_seconds"], 3)
    return out


def main() -> None:
    sys.path.insert(0, str(REPO / "benchmarks"))
    import tracking_load

    ap = tracking_load.Parser()
    ap.add_argument("mode", choices=["nodes", "tracking"])
    ap.add_argument("--num-samples", type=int, default=8)
    ap.add_argument("--budget", type=int, default=None, help="[3000; with --cost, train's 2000]")
    ap.add_argument("--cost", action="store_true",
                    help="tracking: the server's cost (benchmarks/tracking_load.py cost)")
    ap.add_argument("--base", default="6f59148")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--modes", type=lambda s: s.split(","), default=["plain", "auth"])
    ap.add_argument("--repetitions", type=int, default=None)
    ap.add_argument("--no-split", action="store_true")
    ap.add_argument("--per-kind", action=argparse.BooleanOptionalAction, default=True)
    args = ap.parse_args()
    if args.cost and args.mode != "tracking":
        ap.error("--cost is an option of tracking")
    if args.cost:
        if args.runs < 1:
            ap.error("--runs must be >= 1")
        result = tracking_load.cost(args)
        print(json.dumps(result, default=str))
        return
    if args.budget is None:
        args.budget = 3000
    result = nodes(args) if args.mode == "nodes" else tracking(args)
    for k, v in result.items():
        print(f"{k:<24} {v}")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
