"""Tracking load: what a tracking server pays for pgservice's writes, and how many trials one
server core sustains (issue 30, item 5). Everything on 127.0.0.1, PostgreSQL-backed servers.

    python benchmarks/tracking_load.py cost   [--base 6f59148] [--runs 3] [--modes plain,auth]
    python benchmarks/tracking_load.py replay [--recording DIR] [--streams 1,2,4,8,16,24,32,48] [--auth]
    python benchmarks/tracking_load.py record --out DIR -- tune --algo reinforce ...

`cost` (also `benchmarks/cluster.py tracking --cost`): `pgservice train --algo reinforce
--repetitions 20 --budget 2000 --no-progress --output out.json` (models logged) run as a user
runs it against an `mlflow server --workers 2 --serve-artifacts` on a fresh PostgreSQL
database, once per mode: `plain` (no login), `auth` (MLflow's basic-auth app, its credential
cache on: `auth_cache_ttl_seconds`, checked by a probe of 20 logged-in requests' server CPU),
`auth-nocache` (the same, cache off; not in the default modes). The client logs in as a
non-admin user (MLFLOW_TRACKING_USERNAME/PASSWORD). Measured around the command: CPU seconds
of the server's process tree and of PostgreSQL (tests/servers.py reads /proc), the client's
(RUSAGE_CHILDREN), metric rows, store bytes (database + artifact directory). The command's
writes are recorded as applied (each RetryingApplier.apply, by a sitecustomize shim on the
command's PYTHONPATH, so the base commit, which has no recorder, records the same way) and
replayed unpaced, in subsets, each into a new experiment of the same server once the command
is done: CreateRun alone, then CreateRun + each op kind, the metric ops, everything but
metrics, everything. Server CPU of a kind = its subset's minus CreateRun alone's. "metric
path" = the metric ops' (and any op whose name says curve/parquet/returns); "floor" =
everything but them. The same for `--base` (a git worktree, as benchmarks/e2e.py makes it)
and this checkout, `--runs` times each, alternating which goes first; medians and new/base.

`replay`: one `mlflow server --workers 1` pinned to core 1 (taskset), PostgreSQL's CPU
counted too, is driven by N concurrent copies of the write streams of the default sweep
(`pgservice tune --algo reinforce`, 10 sets x 5 repetitions, recorded once with
PGSERVICE_WRITER_RECORD: one file per Ray worker, its trials in sequence = one trial core of
this machine), from this process pinned to core 0, one thread per stream, each at its
recorded pace, its metric writes merged as the writer merges what is waiting in its queue
(the writer's own _merge_waiting when it has one). Each stream writes into its own
experiment; a CreateRun's parent that is a run of the recording's store (the sweep run) is
replaced by a parent run made per stream, so is any tag value holding that id; creation
tokens are dropped (the ops make new ones). Stream i starts i/N of a trial's length late
(trials do not all start at once). Per N: p50/p95 write latency (each applied op's wall),
lag behind the recorded schedule, server CPU / wall, the client's CPU / wall; N grows until
p95 >= 2 x N=1's p95, or the client's core saturates (then said so: the answer is a lower bound).

`record`: runs `pgservice ARGS` with PGSERVICE_WRITER_RECORD=DIR (or the apply shim,
`--at apply`) and lists the recording files.

Prints a table and one JSON line.
"""

from __future__ import annotations

import argparse
import copy
import inspect
import json
import os
import platform
import queue
import re
import resource
import secrets
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _servers():
    """This checkout's tests/servers.py, by path: a replay of a base's recording runs with the
    base's tree first on PYTHONPATH (its pgservice, and its older tests/)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("pgservice_load_servers", REPO / "tests" / "servers.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_s = _servers()
MlflowServer, PostgresCpu, PostgresDatabase = _s.MlflowServer, _s.PostgresCpu, _s.PostgresDatabase
basic_auth_env, tree_cpu_seconds = _s.basic_auth_env, _s.tree_cpu_seconds

RECORD_ENV = "PGSERVICE_WRITER_RECORD"  # pgservice/tracking/writer.py's recorder
APPLY_RECORD_ENV = "PGSERVICE_APPLY_RECORD"  # this file's shim (sitecustomize)
TRAIN_ARGS = ["train", "--algo", "reinforce", "--repetitions", "20", "--budget", "2000", "--no-progress",
              "--output", "out.json"]
SWEEP_ARGS = ["tune", "--algo", "reinforce", "--no-progress", "--output", "out.json", "--name", "load"]
ADMIN = ("admin", "admin-" + secrets.token_hex(8))
USER = ("trainer", "trainer-" + secrets.token_hex(8))
MARKERS = ("_Barrier", "_Stop")  # the writer's own messages: not writes
CLIENT_ONLY = ("WarmUp", "NameRun")  # ops that send nothing to the server
METRIC_WORDS = ("metric", "curve", "parquet", "returns")  # op class names on the metric path


def bad(message: str) -> None:
    print(f"tracking_load: {message}", file=sys.stderr)
    raise SystemExit(2)


def median(xs):
    xs = [x for x in xs if x is not None]
    return statistics.median(xs) if xs else None


def dir_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file()) if Path(path).exists() else 0


# -- servers --------------------------------------------------------------------------------


class Server:
    """A fresh PostgreSQL database and an `mlflow server` on it (mode plain, auth, auth-nocache);
    the CPU seconds its process tree and PostgreSQL have used."""

    def __init__(self, scratch: Path, mode: str = "plain", workers: int = 2, cpus: str | None = None,
                 artifacts: str = "proxied") -> None:
        self.scratch, self.mode = scratch, mode
        scratch.mkdir(parents=True, exist_ok=True)
        self.db = PostgresDatabase("pgservice_load")
        self.artifacts = scratch / "artifacts"
        env = {}
        if mode != "plain":
            env = basic_auth_env(scratch / "auth", self.db.uri, ADMIN[1], admin_username=ADMIN[0],
                                 cache_ttl_seconds=0 if mode == "auth-nocache" else 600)
        self.server = MlflowServer(self.db.uri, self.artifacts, scratch / "server.log", workers=workers,
                                   app_name=None if mode == "plain" else "basic-auth", env=env, cpus=cpus,
                                   serve_artifacts=artifacts == "proxied")
        self.pg = None
        self.probe_ms = None

    @property
    def uri(self) -> str:
        return self.server.uri

    def client_env(self) -> dict[str, str]:
        if self.mode == "plain":
            return {}
        return {"MLFLOW_TRACKING_USERNAME": USER[0], "MLFLOW_TRACKING_PASSWORD": USER[1]}

    def start(self) -> Server:
        self.db.create()
        try:
            self.server.start()
            self.pg = PostgresCpu()
            if self.mode != "plain":
                self.server.create_user(*USER, admin=ADMIN)
                self.probe_ms = self.probe()
            self.warm()
        except BaseException:
            self.stop()
            raise
        return self

    def warm(self, rounds: int = 6) -> None:
        """A few of each write on a scratch experiment, so that every worker has served each
        kind of request once before anything is measured (a worker's first requests import
        and build what it serves: a cost of a fresh server, not of the writes; a cluster's
        server runs for weeks)."""
        import requests

        auth = USER if self.mode != "plain" else None
        s, api = requests.Session(), f"{self.uri}/api/2.0/mlflow"
        exp = s.post(f"{api}/experiments/create", json={"name": f"warm-{uuid.uuid4().hex[:6]}"}, auth=auth,
                     timeout=30).json()["experiment_id"]
        for i in range(rounds):
            run = s.post(f"{api}/runs/create", json={"experiment_id": exp, "run_name": f"warm{i}"}, auth=auth,
                         timeout=30).json()["run"]["info"]["run_id"]
            s.post(f"{api}/runs/log-batch", auth=auth, timeout=30, json={
                "run_id": run, "metrics": [{"key": "m", "value": 1.0, "timestamp": 0, "step": k} for k in range(50)],
                "params": [{"key": "p", "value": "1"}], "tags": [{"key": "t", "value": "1"}]}).raise_for_status()
            s.get(f"{api}/runs/get", params={"run_id": run}, auth=auth, timeout=30).raise_for_status()
            s.post(f"{api}/runs/search", json={"experiment_ids": [exp], "max_results": 1}, auth=auth,
                   timeout=30).raise_for_status()
            if self.server.serve_artifacts:
                s.put(f"{self.uri}/api/2.0/mlflow-artifacts/artifacts/{exp}/{run}/artifacts/warm.txt", data=b"warm",
                      auth=auth, timeout=30).raise_for_status()
            s.post(f"{api}/runs/update", json={"run_id": run, "status": "FINISHED"}, auth=auth,
                   timeout=30).raise_for_status()

    def probe(self, n: int = 20) -> float:
        """Server CPU ms per logged-in request (a one-row experiment search): with the
        credential cache on, PBKDF2 runs once per worker; off, once per request."""
        import requests

        s = requests.Session()
        url = f"{self.uri}/api/2.0/mlflow/experiments/search?max_results=1"
        for _ in range(4):  # each worker verifies once
            s.get(url, auth=USER, timeout=30).raise_for_status()
        before = tree_cpu_seconds(self.server.pid)
        for _ in range(n):
            s.get(url, auth=USER, timeout=30).raise_for_status()
        return round((tree_cpu_seconds(self.server.pid) - before) / n * 1000, 1)

    def cpu(self) -> dict[str, float]:
        return {"mlflow": tree_cpu_seconds(self.server.pid), "postgres": self.pg.seconds(),
                "postgres_this_db": self.pg.database(self.db.name)}

    def metric_rows(self) -> int:
        return int(self.db.query("SELECT count(*) FROM metrics")[0][0])

    def store_bytes(self) -> dict[str, int]:
        db, art = self.db.size_bytes(), dir_bytes(self.artifacts)
        return {"database": db, "artifacts": art, "total": db + art}

    def stop(self) -> None:
        try:
            self.server.stop()
        finally:
            if self.pg is not None:
                self.pg.close()
            self.db.drop()


class RemoteServer:
    """A Server started by another process (the cost benchmark's parent): its URI, the
    server's pid and database, to replay into and read CPU from."""

    def __init__(self, uri: str, pid: int, database: str, env: dict[str, str]) -> None:
        self.uri, self.pid, self.database, self.env = uri, pid, database, env
        self.pg = PostgresCpu()

    def client_env(self) -> dict[str, str]:
        return dict(self.env)

    def cpu(self) -> dict[str, float]:
        return {"mlflow": tree_cpu_seconds(self.pid), "postgres": self.pg.seconds(),
                "postgres_this_db": self.pg.database(self.database)}


def cpu_delta(after: dict, before: dict) -> dict[str, float]:
    out = {k: round(after[k] - before[k], 2) for k in ("mlflow", "postgres")}
    out["total"] = round(out["mlflow"] + out["postgres"], 2)
    # The backends alive at both reads (pooled connections); a backend started in between counts whole.
    out["postgres_this_db"] = round(after["postgres_this_db"] - before["postgres_this_db"], 2)
    return out


# -- running pgservice and recording its writes ------------------------------------------------

SHIM = '''"""pgservice tracking_load shim: records every op a RetryingApplier applies (before it
is applied) as pickled (seconds since the first, op) pairs in $PGSERVICE_APPLY_RECORD/apply-<pid>.pickle."""
import os
_dir = os.environ.get("PGSERVICE_APPLY_RECORD")
if _dir:
    try:
        from pgservice.tracking import retry as _retry
    except Exception:  # noqa: BLE001 - nothing to record in this process
        _retry = None
    if _retry is not None and hasattr(_retry, "RetryingApplier"):
        import pickle
        import time
        _orig = _retry.RetryingApplier.apply
        _state = {}

        def _apply(self, op):
            if "f" not in _state:
                os.makedirs(_dir, exist_ok=True)
                _state["f"] = open(os.path.join(_dir, f"apply-{os.getpid()}.pickle"), "ab")
                _state["t0"] = time.monotonic()
            pickle.dump((time.monotonic() - _state["t0"], op), _state["f"])
            _state["f"].flush()
            return _orig(self, op)

        _retry.RetryingApplier.apply = _apply
'''


def pgservice(tree: Path, args: list[str], cwd: Path, env: dict | None = None,
              timeout: float = 3600) -> dict:
    """Run `python -m pgservice ARGS` of tree (its PYTHONPATH, this venv) in cwd; wall and the
    CPU seconds of its process tree (RUSAGE_CHILDREN: every descendant it waited for)."""
    full = {**{k: v for k, v in os.environ.items()
               if k not in ("MLFLOW_TRACKING_URI", "RAY_ADDRESS", "PYTHONPATH", RECORD_ENV, APPLY_RECORD_ENV,
                            "MLFLOW_TRACKING_USERNAME", "MLFLOW_TRACKING_PASSWORD")},
            "PGSERVICE_HOME": str(cwd), "PYTHONPATH": str(tree), "GIT_PYTHON_REFRESH": "quiet", **(env or {})}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pgservice", *args], cwd=cwd, env=full, capture_output=True,
                          text=True, timeout=timeout)
    wall = time.perf_counter() - started
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    (cwd / "pgservice.stderr").write_text(proc.stderr)
    if proc.returncode != 0:
        raise RuntimeError(f"{tree}: pgservice {' '.join(args)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return {"wall": wall, "client_cpu": (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)}


def record(args: list[str], cwd: Path, out: Path, tree: Path = REPO, env: dict | None = None,
           at: str = "writer") -> tuple[dict, list[Path]]:
    """Run pgservice with its writes recorded into out: at="writer", the tracking writer's own
    recorder (PGSERVICE_WRITER_RECORD: every message it takes from its queue, writer-<pid>.pickle);
    at="apply", this file's shim (every op as applied, merged, apply-<pid>.pickle; works on
    a tree without the recorder). The command's figures and the recording files."""
    out.mkdir(parents=True, exist_ok=True)
    env = dict(env or {})
    if at == "writer":
        text = (tree / "pgservice" / "tracking" / "writer.py").read_text()
        if RECORD_ENV not in text:
            raise RuntimeError(f"{tree}'s tracking writer has no recorder ({RECORD_ENV}); use at='apply'")
        env[RECORD_ENV] = str(out)
        path = str(tree)
    else:
        shim = cwd / "shim"
        shim.mkdir(parents=True, exist_ok=True)
        (shim / "sitecustomize.py").write_text(SHIM)
        env[APPLY_RECORD_ENV] = str(out)
        path = f"{shim}{os.pathsep}{tree}"
    got = pgservice(tree, args, cwd, {**env, "PYTHONPATH": path})
    files = sorted(out.glob("*.pickle"))
    if not files:
        raise RuntimeError(f"pgservice {' '.join(args)} recorded nothing into {out}")
    return got, files


def read_stream(path: Path) -> list[tuple[float, object]]:
    """A recording's (seconds, op) pairs, the writer's markers left out. Read with this
    checkout's pgservice (the ops' classes): a base's recording needs ops it still has."""
    try:
        from pgservice.tracking.writer_instruments import read_recording
    except ImportError:
        read_recording = None
    if read_recording is not None:
        pairs = read_recording(str(path))
    else:
        import pickle

        pairs = []
        with open(path, "rb") as f:
            while True:
                try:
                    pairs.append(pickle.load(f))
                except EOFError:
                    break
    return [(float(t), m) for t, m in pairs if type(m).__name__ not in MARKERS]


# -- replay ---------------------------------------------------------------------------------


def kind(op) -> str:
    return type(op).__name__


def is_metric(op) -> bool:
    return any(w in kind(op).lower() for w in METRIC_WORDS)


def foreign_ids(ops: list) -> set[str]:
    """Run ids of the recording's store the stream refers to: CreateRun parents that are no
    key the stream created before."""
    keys, out = set(), set()
    for _, op in ops:
        if kind(op) == "CreateRun":
            if op.parent is not None and op.parent not in keys:
                out.add(op.parent)
            keys.add(op.key)
        elif kind(op) in ("NameRun", "AdoptRun"):
            raise RuntimeError("the recording continues runs of its own store (a restored trial: "
                               f"{kind(op)} {op.run_id}); record a fresh command")
    return out


def rewrite(ops: list, experiment: str, parent_id: str | None, foreign: set[str],
            keep=None) -> list[tuple[float, object]]:
    """The stream's ops for one replay: copies, into experiment, foreign run ids -> parent_id,
    no creation tokens; keep(op) -> bool selects a subset (CreateRun always kept)."""
    from pgservice.tracking.schema import Tag

    def fix(tags: dict) -> dict:
        return {k: (parent_id if v in foreign and parent_id else v) for k, v in tags.items()
                if k != Tag.CREATE_TOKEN}

    out = []
    for t, op in ops:
        k = kind(op)
        if keep is not None and k != "CreateRun" and not keep(op):
            continue
        op = copy.deepcopy(op)
        if k == "CreateRun":
            op.experiment = experiment
            op.tags = fix(op.tags)
            if op.parent in foreign:
                op.parent = parent_id
        elif k == "PurgeRuns":
            op.experiment = experiment
            op.tags = fix(op.tags)
        elif k == "SetTags":
            op.tags = fix(op.tags)
        out.append((t, op))
    return out


class _Due:
    """A queue view of a stream for the writer's _merge_waiting: the ops recorded no later
    than now, as if waiting in the writer's queue."""

    def __init__(self, ops, i: int, now: float) -> None:
        self.ops, self.i, self.now = ops, i, now

    def get_nowait(self):
        if self.i >= len(self.ops) or self.ops[self.i][0] > self.now:
            raise queue.Empty
        self.i += 1
        return self.ops[self.i - 1][1]


def _writer_merge():
    """The writer's _merge_waiting(first, inbox) if it has one of that shape, else None."""
    try:
        from pgservice.tracking.writer import _merge_waiting
    except ImportError:
        return None
    params = list(inspect.signature(_merge_waiting).parameters)
    return _merge_waiting if params[:2] == ["first", "inbox"] else None


_CURRENT = threading.local()  # the StreamResult of the stream this thread plays


def _time_requests() -> None:
    """Record every HTTP request's wall time (request sent to answer read) in the StreamResult
    of the thread that makes it: the server's write latency as a client sees it, without the
    client's own work inside an op (a model's export, a histogram's drawing), which on a
    cluster each trial's writer does on its own node but here all streams share one core."""
    import requests.adapters

    real = requests.adapters.HTTPAdapter.send
    if getattr(real, "_pgservice_timed", False):
        return

    def send(self, request, *args, **kwargs):
        started = time.perf_counter()
        try:
            return real(self, request, *args, **kwargs)
        finally:
            result = getattr(_CURRENT, "result", None)
            if result is not None:
                took = time.perf_counter() - started
                result.requests.append(took)
                n, total = result.endpoints.get(key := endpoint(request.method, request.path_url), (0, 0.0))
                result.endpoints[key] = (n + 1, total + took)

    send._pgservice_timed = True
    requests.adapters.HTTPAdapter.send = send


def endpoint(method: str, path: str) -> str:
    """A request's endpoint without its ids: `POST runs/log-batch`, `GET logged-models/{id}`,
    an artifact upload by its file's name (`PUT artifacts/MLmodel`, chunks' ranges dropped)."""
    path = path.split("?")[0]
    if "/mlflow-artifacts/" in path:
        name = re.sub(r"_\d{9}-\d{9}", "", path.rsplit("/", 1)[-1])
        return f"{method} artifacts/{name}"
    path = re.sub(r"^/(ajax-)?api/2\.0/mlflow/", "", path)
    return f"{method} {re.sub(r'm-[0-9a-f]{32}', '{id}', path)}"


class StreamResult:
    def __init__(self, name: str) -> None:
        self.name = name
        self.requests: list[float] = []  # seconds, per HTTP request (_time_requests)
        self.endpoints: dict[str, tuple[int, float]] = {}  # endpoint() -> (requests, seconds)
        self.latency: list[tuple[str, float]] = []  # (kind, seconds) per applied op
        self.lag: list[float] = []  # seconds behind schedule at each op's start
        self.errors: list[str] = []
        self.wall = 0.0
        self.recorded = 0.0  # the recording's length (last op's time)
        self.ops = 0


def _metric_ops():
    from pgservice.tracking import ops as ops_module

    return getattr(ops_module, "METRIC_OPS", ())


def play_stream(uri: str, ops: list, paced: bool, retry_seconds: float, result: StreamResult,
                start_at: float, merge=None) -> None:
    from pgservice.tracking.ops import RunStore
    from pgservice.tracking.retry import RetryingApplier

    applier = RetryingApplier(RunStore(uri), retry_seconds=retry_seconds)
    _CURRENT.result = result
    metric_ops = _metric_ops()
    result.recorded = ops[-1][0] if ops else 0.0
    now = time.perf_counter()
    if paced and start_at > now:
        time.sleep(start_at - now)
    t0 = time.perf_counter()
    i = 0
    try:
        while i < len(ops):
            t, op = ops[i]
            if paced:
                wait = t0 + t - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
                result.lag.append(max(0.0, time.perf_counter() - (t0 + t)))
            i += 1
            batch = [op]
            if merge is not None and paced and isinstance(op, metric_ops):
                due = _Due(ops, i, time.perf_counter() - t0)
                batch, held = merge(op, due)
                i = due.i
                if held is not None:
                    # read ahead as the writer does: applied next (a marker never is: skipped on read)
                    i -= 1
            for o in batch:
                started = time.perf_counter()
                applier.apply(o)
                if kind(o) not in CLIENT_ONLY:
                    result.latency.append((kind(o), time.perf_counter() - started))
                result.ops += 1
            if applier.errors:
                result.errors = list(applier.errors)
                return
    except Exception as err:  # noqa: BLE001 - reported with the stream
        result.errors.append(f"{type(err).__name__}: {err}")
    finally:
        result.wall = time.perf_counter() - t0


def parent_run(uri: str, experiment: str) -> str:
    from mlflow import MlflowClient

    from pgservice.tracking.store import ensure_experiment

    client = MlflowClient(uri)
    run = client.create_run(ensure_experiment(uri, experiment), run_name="replay-parent",
                            tags={"pgservice.kind": "sweep"})
    return run.info.run_id


def _writer_env() -> None:
    """The MLflow client settings the replayed pgservice's writer process makes, made here
    too: e.g. a writer that suppresses MLflow's run-URL print makes no get_run a run end, and
    its replay must not. Its `writer.CLIENT_ENV`; a tree from before that constant (a base
    compared against): the `os.environ.setdefault(...)` calls in its writer's source."""
    import inspect

    from pgservice.tracking import writer

    settings = getattr(writer, "CLIENT_ENV", None)
    if settings is None:
        settings = dict(re.findall(r'os\.environ\.setdefault\("([A-Z_]+)", "([^"]*)"\)', inspect.getsource(writer)))
    for name, value in settings.items():
        os.environ.setdefault(name, value)


def replay(server, streams: list[list], *, paced: bool, label: str, keep=None, spread: float = 0.0,
           retry_seconds: float = 60.0) -> dict:
    """Replay the streams concurrently (one thread each) into experiments of their own;
    the server's and PostgreSQL's CPU around it, the client's own CPU, latencies and lags."""
    os.environ.update(server.client_env())
    _writer_env()
    _time_requests()
    merge = _writer_merge()
    jobs = []
    for i, ops in enumerate(streams):
        foreign = foreign_ids(ops)
        experiment = f"replay-{label}-{uuid.uuid4().hex[:6]}-{i}"
        parent = parent_run(server.uri, experiment) if foreign else None
        jobs.append((f"{label}-{i}", experiment, rewrite(ops, experiment, parent, foreign, keep)))
    results = [StreamResult(name) for name, _, _ in jobs]
    n = len(jobs)
    cpu0, own0, t0 = server.cpu(), time.process_time(), time.perf_counter()
    start = time.perf_counter() + 0.2
    threads = [threading.Thread(target=play_stream, args=(server.uri, ops, paced, retry_seconds, r,
                                                          start + spread * i / max(n, 1), merge), daemon=True)
               for (_, _, ops), r in zip(jobs, results)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    wall, own = time.perf_counter() - t0, time.process_time() - own0
    cpu = cpu_delta(server.cpu(), cpu0)
    lat = [s for r in results for _, s in r.latency]
    by_kind: dict[str, list[float]] = {}
    for r in results:
        for k, s in r.latency:
            by_kind.setdefault(k, []).append(s)
    lags = [x for r in results for x in r.lag]
    return {
        "streams": n, "wall": wall, "server_cpu": cpu, "client_cpu": own, "client_util": own / wall,
        "server_util": cpu["mlflow"] / wall, "postgres_util": cpu["postgres"] / wall,
        "ops": sum(r.ops for r in results), "latency": summary(lat), "lag": summary(lags),
        "requests": sum(len(r.requests) for r in results),
        "by_endpoint": _by_endpoint(results),
        "request_latency": summary([x for r in results for x in r.requests]),
        "behind_at_end_s": median([r.wall - r.recorded for r in results]),
        "by_kind": {k: {"n": len(v), **summary(v)} for k, v in sorted(by_kind.items())},
        "ops_per_s": [round(r.ops / r.wall, 2) if r.wall else 0.0 for r in results],
        "errors": [e for r in results for e in r.errors][:5],
        "experiments": [e for _, e, _ in jobs],
    }


def _by_endpoint(results: list[StreamResult]) -> dict[str, dict]:
    """Requests and their mean latency per endpoint, over the streams, most requests first."""
    merged: dict[str, list] = {}
    for r in results:
        for key, (n, total) in r.endpoints.items():
            acc = merged.setdefault(key, [0, 0.0])
            acc[0] += n
            acc[1] += total
    return {k: {"n": n, "mean_ms": round(total / n * 1000, 1)}
            for k, (n, total) in sorted(merged.items(), key=lambda kv: -kv[1][0])}


def pct(xs: list[float], q: float) -> float | None:
    if not xs:
        return None
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def summary(xs: list[float]) -> dict:
    return {"p50_ms": _ms(pct(xs, 0.50)), "p95_ms": _ms(pct(xs, 0.95)), "max_ms": _ms(max(xs) if xs else None)}


def _ms(x):
    return None if x is None else round(x * 1000, 1)


# -- cost -----------------------------------------------------------------------------------


def tree_for(base: str) -> Path:
    sys.path.insert(0, str(REPO / "benchmarks"))
    from e2e import tree_for as e2e_tree_for

    return e2e_tree_for(base)


def _of_kind(k: str):
    """keep() of one op kind's subset (a model's warm-up with the models: it writes nothing)."""
    return lambda op: kind(op) == k or (k == "LogModel" and kind(op) == "WarmUp")


def split(server, ops: list, per_kind: bool, episodes: int) -> dict:
    """Server CPU by op kind, by replaying subsets of one recorded stream unpaced."""
    kinds = sorted({kind(op) for _, op in ops} - {"CreateRun"} - set(CLIENT_ONLY))
    counts = {}
    for _, op in ops:
        counts[kind(op)] = counts.get(kind(op), 0) + 1
    subsets = {"create": lambda op: False,
               "metrics": is_metric,
               "non_metrics": lambda op: not is_metric(op),
               "all": lambda op: True}
    if per_kind:
        for k in kinds:
            subsets[f"kind:{k}"] = _of_kind(k)
    got = {}
    for name, keep in subsets.items():
        r = replay(server, [ops], paced=False, label=name.replace(":", "-"), keep=keep)
        if r["errors"]:
            raise RuntimeError(f"replay {name}: {r['errors']}")
        got[name] = r["server_cpu"]["total"]
    create = got["create"]
    metric_path = got["metrics"] - create
    out = {"replay_total_cpu_s": round(got["all"], 2), "create_runs_cpu_s": round(create, 2),
           "metric_path_cpu_s": round(metric_path, 2), "floor_cpu_s": round(got["non_metrics"], 2),
           "metric_path_cpu_per_1000_episodes": round(metric_path / episodes * 1000, 3) if episodes else None,
           "sum_check": round((metric_path + got["non_metrics"]) / got["all"], 3) if got["all"] else None,
           "op_counts": counts}
    if per_kind:
        out["by_kind_cpu_s"] = {k: round(got[f"kind:{k}"] - create, 2) for k in kinds}
        out["by_kind_cpu_s"]["CreateRun"] = round(create, 2)
        if counts.get("LogModel"):
            out["cpu_per_model_s"] = round(out["by_kind_cpu_s"]["LogModel"] / counts["LogModel"], 3)
    return out


def split_in(tree: Path, server: Server, files: list[Path], per_kind: bool, episodes: int, cwd: Path) -> dict:
    """split() in a process of tree's own pgservice (its ops read and applied as that
    version applies them), against the running server."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "_split", "--uri", server.uri, "--server-pid",
           str(server.server.pid), "--database", server.db.name, "--episodes", str(episodes),
           *(["--per-kind"] if per_kind else []), *map(str, files)]
    env = {**{k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "MLFLOW_TRACKING_URI")},
           "PYTHONPATH": str(tree), "GIT_PYTHON_REFRESH": "quiet", "LOAD_CLIENT_ENV": json.dumps(server.client_env())}
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=3600)
    (cwd / "split.stderr").write_text(proc.stderr)
    if proc.returncode != 0:
        raise RuntimeError(f"split replay failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def cost_once(side: str, tree: Path, mode: str, args, scratch: Path) -> dict:
    cwd = scratch / f"{side}-{mode}"
    cwd.mkdir(parents=True)
    server = Server(cwd / "server", mode).start()
    try:
        cmd = [*TRAIN_ARGS, "--tracking-uri", server.uri]
        if args.repetitions is not None:
            cmd[cmd.index("--repetitions") + 1] = str(args.repetitions)
        if args.budget is not None:
            cmd[cmd.index("--budget") + 1] = str(args.budget)
        before = server.cpu()
        got, files = record(cmd, cwd, cwd / "recording", tree=tree, env=server.client_env(), at="apply")
        cpu = cpu_delta(server.cpu(), before)
        out = json.loads((cwd / "out.json").read_text())
        episodes = sum(r["train_episodes"] for r in out["repetitions"])
        row = {"side": side, "mode": mode, "wall_s": round(got["wall"], 1), "client_cpu_s": round(got["client_cpu"], 2),
               "server_cpu_s": cpu, "episodes": episodes,
               "server_cpu_per_1000_episodes": round(cpu["total"] / episodes * 1000, 3),
               "metric_rows": server.metric_rows(), "store_bytes": server.store_bytes(),
               "auth_probe_ms_per_request": server.probe_ms, "scratch": str(cwd)}
        if not args.no_split:
            row["split"] = split_in(tree, server, files, args.per_kind, episodes, cwd)
        return row
    finally:
        server.stop()


def cost(args) -> dict:
    for mode in args.modes:
        if mode not in ("plain", "auth", "auth-nocache"):
            bad(f"--modes: unknown mode {mode!r} (plain, auth, auth-nocache)")
    trees = {"base": tree_for(args.base), "new": REPO}
    scratch = Path(tempfile.mkdtemp(prefix="pgservice-load-cost-"))
    report = {"benchmark": "tracking_load cost", "base": args.base,
              "new": subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                                    text=True).stdout.strip() + ("+dirty" if _dirty() else ""),
              "runs": args.runs, "command": " ".join(TRAIN_ARGS), "machine": platform.node(), "cpus": os.cpu_count(),
              "date": time.strftime("%Y-%m-%d %H:%M"), "modes": {}}
    print(f"{'mode':<13} {'run':>3} {'side':>4} {'srv cpu':>8} {'mlflow':>7} {'pg':>6} {'/1k ep':>7} {'metric/1k':>9} "
          f"{'floor':>6} {'client':>7} {'rows':>7} {'store MB':>8} {'wall':>6}", flush=True)
    for mode in args.modes:
        rows = []
        for k in range(args.runs):
            order = ("base", "new") if k % 2 == 0 else ("new", "base")
            for side in order:
                row = cost_once(side, trees[side], mode, args, scratch / f"run{k}")
                row["run"] = k + 1
                rows.append(row)
                sp = row.get("split", {})
                print(f"{mode:<13} {k + 1:>3} {side:>4} {row['server_cpu_s']['total']:>8} "
                      f"{row['server_cpu_s']['mlflow']:>7} {row['server_cpu_s']['postgres']:>6} "
                      f"{row['server_cpu_per_1000_episodes']:>7} {sp.get('metric_path_cpu_per_1000_episodes', '-'):>9} "
                      f"{sp.get('floor_cpu_s', '-'):>6} {row['client_cpu_s']:>7} {row['metric_rows']:>7} "
                      f"{row['store_bytes']['total'] / 1e6:>8.1f} {row['wall_s']:>6}", flush=True)
        med = {}
        for side in ("base", "new"):
            mine = [r for r in rows if r["side"] == side]
            med[side] = {
                "server_cpu_s": median([r["server_cpu_s"]["total"] for r in mine]),
                "mlflow_cpu_s": median([r["server_cpu_s"]["mlflow"] for r in mine]),
                "postgres_cpu_s": median([r["server_cpu_s"]["postgres"] for r in mine]),
                "server_cpu_per_1000_episodes": median([r["server_cpu_per_1000_episodes"] for r in mine]),
                "metric_path_cpu_per_1000_episodes": median([r.get("split", {}).get(
                    "metric_path_cpu_per_1000_episodes") for r in mine]),
                "floor_cpu_s": median([r.get("split", {}).get("floor_cpu_s") for r in mine]),
                "client_cpu_s": median([r["client_cpu_s"] for r in mine]),
                "metric_rows": median([r["metric_rows"] for r in mine]),
                "store_bytes": median([r["store_bytes"]["total"] for r in mine]),
                "episodes": median([r["episodes"] for r in mine]),
            }

        def ratio(key, med=med):
            b, n = med["base"][key], med["new"][key]
            return round(n / b, 3) if b and n is not None else None

        summary_ = {"median": med, "ratio_new_over_base": {
            k: ratio(k) for k in ("server_cpu_s", "metric_path_cpu_per_1000_episodes", "metric_rows",
                                  "client_cpu_s", "store_bytes", "floor_cpu_s")}, "runs": rows}
        report["modes"][mode] = summary_
        print(f"{mode}: median server CPU base {med['base']['server_cpu_s']} s, new {med['new']['server_cpu_s']} s "
              f"(ratio {summary_['ratio_new_over_base']['server_cpu_s']}); metric path /1000 episodes base "
              f"{med['base']['metric_path_cpu_per_1000_episodes']}, "
              f"new {med['new']['metric_path_cpu_per_1000_episodes']} "
              f"(ratio {summary_['ratio_new_over_base']['metric_path_cpu_per_1000_episodes']}); metric rows "
              f"{med['base']['metric_rows']} -> {med['new']['metric_rows']} "
              f"(ratio {summary_['ratio_new_over_base']['metric_rows']})", flush=True)
        for side in ("base", "new"):
            sp = next((r["split"] for r in rows if r["side"] == side and "by_kind_cpu_s" in r.get("split", {})), None)
            if sp:
                print(f"  {side} server CPU by op kind (s): {sp['by_kind_cpu_s']}; per model "
                      f"{sp.get('cpu_per_model_s')} s; ops {sp['op_counts']}", flush=True)
    return report


def _dirty() -> bool:
    out = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "pgservice"], cwd=REPO,
                         capture_output=True, text=True).stdout
    return bool(out.strip())


# -- replay load test -------------------------------------------------------------------------


def load_test(args) -> dict:
    try:
        levels = [int(x) for x in args.streams.split(",")]
    except ValueError:
        bad(f"--streams: not a list of integers: {args.streams!r}")
    if not levels or min(levels) < 1 or levels != sorted(levels) or levels[0] != 1:
        bad("--streams: increasing positive integers starting at 1")
    scratch = Path(tempfile.mkdtemp(prefix="pgservice-load-replay-"))
    if args.recording:
        files = sorted(Path(args.recording).glob("writer-*.pickle"))
        if not files:
            bad(f"--recording: no writer-*.pickle in {args.recording}")
        recorded = {"recording": str(args.recording)}
    else:
        rec_dir = scratch / "recording"
        got, files = record(SWEEP_ARGS, scratch, rec_dir)
        recorded = {"recording": str(rec_dir), "record_wall_s": round(got["wall"], 1),
                    "record_client_cpu_s": round(got["client_cpu"], 2)}
        print(f"recorded `pgservice {' '.join(SWEEP_ARGS)}` in {got['wall']:.0f} s: {len(files)} writer streams "
              f"in {rec_dir}", flush=True)
    streams = [read_stream(f) for f in files]
    streams = [s for s in streams if any(kind(op) == "CreateRun" for _, op in s)]
    if args.seconds:
        streams = [[(t, op) for t, op in s if t <= args.seconds] for s in streams]
    # one trial's length: a stream's duration over the trials (set runs) it holds
    trials = [sum(1 for _, op in s if kind(op) == "CreateRun" and op.key == "set") or 1 for s in streams]
    trial_len = median([s[-1][0] / n for s, n in zip(streams, trials)])
    mix: dict[str, int] = {}
    for s in streams:
        for _, op in s:
            mix[kind(op)] = mix.get(kind(op), 0) + 1
    rec_info = {**recorded, "streams_recorded": len(streams), "stream_seconds": [round(s[-1][0], 1) for s in streams],
                "trials_per_stream": trials, "trial_seconds": round(trial_len, 1),
                "recorded_ops_per_s": [round(len(s) / s[-1][0], 2) for s in streams], "request_mix": mix}
    print(f"streams: {rec_info['stream_seconds']} s long, {trials} trials, {rec_info['recorded_ops_per_s']} ops/s "
          f"as recorded; mix {mix}", flush=True)
    os.sched_setaffinity(0, {args.client_core})
    report = {"benchmark": "tracking_load replay", "mode": "auth" if args.auth else "plain",
              "artifacts": args.artifacts,
              "server": f"mlflow server --workers 1, taskset -c {args.server_core}, PostgreSQL backend",
              "client_core": args.client_core, "machine": platform.node(), "cpus": os.cpu_count(),
              "date": time.strftime("%Y-%m-%d %H:%M"), "pgservice": subprocess.run(
                  ["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
              + ("+dirty" if _dirty() else ""), "recording": rec_info, "levels": []}
    server = Server(scratch / "server", "auth" if args.auth else "plain", workers=1,
                    cpus=str(args.server_core), artifacts=args.artifacts).start()
    print(f"{'N':>3} {'op p50':>7} {'op p95':>7} {'req p50':>7} {'req p95':>7} {'x N=1':>6} {'lag p95':>8} "
          f"{'behind':>7} {'srv util':>8} {'pg util':>7} {'client':>6} {'ops/s/stream':>12} {'req/s':>8} "
          f"{'errors':>6}  (ms; x N=1: the {args.criterion} p95)", flush=True)
    base_p95 = None
    answer = None
    try:
        for n in levels:
            chosen = [streams[i % len(streams)] for i in range(n)]
            r = replay(server, chosen, paced=True, label=f"n{n}", spread=trial_len, retry_seconds=args.retry_seconds)
            # the criterion: p95 of the HTTP requests' latency (default), or of whole ops
            p95 = r["request_latency" if args.criterion == "request" else "latency"]["p95_ms"]
            base_p95 = base_p95 or p95
            r["p95_vs_n1"] = round(p95 / base_p95, 2) if base_p95 else None
            r["client_saturated"] = r["client_util"] >= args.saturation
            r.pop("experiments")
            report["levels"].append(r)
            print(f"{n:>3} {r['latency']['p50_ms']:>7} {r['latency']['p95_ms']:>7} "
                  f"{r['request_latency']['p50_ms']:>7} {r['request_latency']['p95_ms']:>7} {r['p95_vs_n1']:>6} "
                  f"{r['lag']['p95_ms']:>8} {r['behind_at_end_s']:>7.1f} {r['server_util']:>8.2f} "
                  f"{r['postgres_util']:>7.2f} {r['client_util']:>6.2f} {median(r['ops_per_s']):>12} "
                  f"{r['requests'] / r['wall'] if r['wall'] else 0:>8.2f} {len(r['errors']):>6}", flush=True)
            if r["errors"]:
                print(f"    errors: {r['errors'][:2]}", flush=True)
            if r["p95_vs_n1"] is not None and r["p95_vs_n1"] >= 2.0:
                answer = {"p95_doubled_at": n, "sustained": report["levels"][-2]["streams"]
                          if len(report["levels"]) > 1 else None, "client_saturated": r["client_saturated"]}
                break
            if r["client_saturated"]:
                answer = {"p95_doubled_at": None, "client_saturated_at": n,
                          "sustained_at_least": n, "note": "the replay client's core saturated before p95 doubled"}
                break
    finally:
        server.stop()
    if answer is None:
        answer = {"p95_doubled_at": None, "sustained_at_least": levels[-1], "note": "p95 never doubled"}
    report["answer"] = answer
    print(f"answer: {answer}", flush=True)
    if report["levels"]:
        first = report["levels"][0]
        print(f"  N=1 requests by endpoint ({first['requests']} in {first['wall']:.0f} s): "
              + ", ".join(f"{k} {v['n']} ({v['mean_ms']} ms)" for k, v in first["by_endpoint"].items()), flush=True)
    for lv in report["levels"]:
        print(f"  N={lv['streams']}: by kind p95 ms "
              f"{ {k: v['p95_ms'] for k, v in lv['by_kind'].items()} }; ops/s per stream {lv['ops_per_s'][:8]}",
              flush=True)
    return report


# -- command line -----------------------------------------------------------------------------


class Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2
        print(f"tracking_load: {message}", file=sys.stderr)
        raise SystemExit(2)


def add_cost_args(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--base", default="6f59148")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--modes", type=lambda s: s.split(","), default=["plain", "auth"])
    ap.add_argument("--repetitions", type=int, default=None, help="instead of train's 20")
    ap.add_argument("--budget", type=int, default=None, help="instead of train's 2000")
    ap.add_argument("--no-split", action="store_true", help="no replay of the recorded stream")
    ap.add_argument("--per-kind", action=argparse.BooleanOptionalAction, default=True)


def main(argv: list[str] | None = None) -> None:
    ap = Parser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="command", required=True, parser_class=Parser)
    c = sub.add_parser("cost")
    add_cost_args(c)
    r = sub.add_parser("replay")
    r.add_argument("--recording", help="a directory of writer-*.pickle (default: record the sweep now)")
    r.add_argument("--streams", default="1,2,4,8,16,24,32,48")
    r.add_argument("--auth", action="store_true", help="the basic-auth app, its credential cache on")
    r.add_argument("--seconds", type=float, default=None, help="replay only this much of each stream")
    r.add_argument("--artifacts", choices=["proxied", "direct"], default="proxied",
                   help="direct: the server --no-serve-artifacts, the replay writing artifacts to their root itself "
                        "(shared storage every node mounts), not through the server")
    r.add_argument("--server-core", type=int, default=1)
    r.add_argument("--client-core", type=int, default=0)
    r.add_argument("--saturation", type=float, default=0.9, help="client CPU / wall that counts as saturated")
    r.add_argument("--retry-seconds", type=float, default=60.0)
    r.add_argument("--criterion", choices=["request", "op"], default="request",
                   help="whose p95 must not double: each HTTP request's (default) or each whole op's")
    sp = sub.add_parser("_split")  # internal: split() of recorded files against a running server
    sp.add_argument("--uri", required=True)
    sp.add_argument("--server-pid", type=int, required=True)
    sp.add_argument("--database", required=True)
    sp.add_argument("--episodes", type=int, required=True)
    sp.add_argument("--per-kind", action="store_true")
    sp.add_argument("files", nargs="+")
    rec = sub.add_parser("record")
    rec.add_argument("--out", required=True)
    rec.add_argument("--at", choices=["writer", "apply"], default="writer")
    rec.add_argument("--tree", default=str(REPO))
    rec.add_argument("args", nargs=argparse.REMAINDER)
    args = ap.parse_args(argv)
    if args.command == "cost":
        if args.runs < 1:
            bad("--runs must be >= 1")
        result = cost(args)
    elif args.command == "_split":
        client_env = json.loads(os.environ.get("LOAD_CLIENT_ENV", "{}"))
        server = RemoteServer(args.uri, args.server_pid, args.database, client_env)
        ops = [pair for f in args.files for pair in read_stream(Path(f))]
        result = split(server, ops, args.per_kind, args.episodes)
    elif args.command == "replay":
        cores = os.sched_getaffinity(0)
        if args.server_core not in cores or args.client_core not in cores or args.server_core == args.client_core:
            bad(f"--server-core/--client-core: two different cores of {sorted(cores)}")
        result = load_test(args)
    else:
        pg_args = [a for a in args.args if a != "--"]
        if not pg_args:
            bad("record: give the pgservice command after --")
        out = Path(args.out).resolve()
        got, files = record(pg_args, Path.cwd(), out, tree=Path(args.tree), at=args.at)
        result = {"wall_s": round(got["wall"], 1), "client_cpu_s": round(got["client_cpu"], 2),
                  "files": [str(f) for f in files],
                  "ops": {str(f): len(read_stream(f)) for f in files}}
    print(json.dumps(result, default=str))


if __name__ == "__main__":
    main()
