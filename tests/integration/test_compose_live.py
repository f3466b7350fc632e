"""The Docker Compose stack, live: built, brought up with two Ray workers and used through the
README's own commands (`docker compose ... run --rm pgservice tune|reproduce-ablation|report`).

Set-up (module fixture): a Docker engine (scripts/ensure-docker.sh: installs Debian's
docker.io / docker-compose / debootstrap and starts dockerd when none answers), base images
(the registry's when it answers, else scripts/make-local-images.sh's from Debian's packages),
the image (scripts/compose-build.sh: the host's pip configuration, Docker's layer cache), a
fresh env file with random secrets, a project name, free loopback ports and a reports
directory owned by a uid that is neither root nor the image's 1000. Tear-down: `down -v`,
whatever happened (and dockerd stopped if the fixture started it).

Real components only: PostgreSQL, the MLflow server behind its login, Ray nodes in
containers, `docker kill`. Every wait is bounded.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
import time
from pathlib import Path

import pytest
import requests

from tests.conftest import episodes_of
from tests.servers import free_port

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]
HOST_UID = 4321  # owns the host's reports directory: neither root nor the image's pgservice (1000)
SWEEP = ["--algo", "reinforce", "--repetitions", "1", "--validation-episodes", "20", "--no-progress"]
MODEL = "pgservice-CartPole-v1-reinforce"


def log(msg: str) -> None:
    print(f"[compose {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def sh(args: list[str], timeout: float, check: bool = True, **kw) -> subprocess.CompletedProcess:
    proc = subprocess.run(args, capture_output=True, text=True, timeout=timeout, cwd=REPO, **kw)
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(args)} -> {proc.returncode}\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}")
    return proc


def compose_command() -> list[str]:
    if subprocess.run(["docker", "compose", "version"], capture_output=True).returncode == 0:
        return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    raise AssertionError("neither `docker compose` (v2) nor `docker-compose` (v1.29) is installed")


def base_images() -> dict[str, str]:
    """The registry's base images when a registry answers, else local ones from Debian's packages."""
    wanted = {"PYTHON_IMAGE": "python:3.11-slim", "POSTGRES_IMAGE": "postgres:16"}
    have = all(sh(["docker", "image", "inspect", i], 30, check=False).returncode == 0 for i in wanted.values())
    if not have:
        have = all(sh(["docker", "pull", "-q", i], 600, check=False).returncode == 0 for i in wanted.values())
    if have:
        return wanted
    log("no image registry answers: local base images from Debian's packages")
    sh(["scripts/make-local-images.sh"], 1500)
    return {"PYTHON_IMAGE": "pgservice-local/python:3.11", "POSTGRES_IMAGE": "pgservice-local/postgres:15"}


class Stack:
    def __init__(self, root: Path) -> None:
        self.project = f"pgstest{secrets.token_hex(3)}"
        self.root = root
        self.reports = root / "reports"
        self.reports.mkdir()
        os.chown(self.reports, HOST_UID, HOST_UID)
        self.mlflow_port, self.dashboard_port = free_port(), free_port()
        self.uri = f"http://127.0.0.1:{self.mlflow_port}"
        self.admin = ("admin", secrets.token_urlsafe(18))
        self.env_file = root / "stack.env"
        self.compose = compose_command()
        self.timings: dict[str, float] = {}

    def write_env(self, images: dict[str, str]) -> None:
        values = {
            "COMPOSE_PROJECT_NAME": self.project,
            "POSTGRES_PASSWORD": secrets.token_urlsafe(18),
            "MLFLOW_ADMIN_USERNAME": self.admin[0],
            "MLFLOW_ADMIN_PASSWORD": self.admin[1],
            "RAY_AUTH_TOKEN": secrets.token_urlsafe(24),
            "RAY_HEAD_CPUS": "1",
            "RAY_WORKER_CPUS": "2",
            "MLFLOW_PORT": str(self.mlflow_port),
            "RAY_DASHBOARD_PORT": str(self.dashboard_port),
            "PGSERVICE_REPORTS": str(self.reports),
            **images,
        }
        self.env_file.write_text("".join(f"{k}={v}\n" for k, v in values.items()))

    def args(self) -> list[str]:
        # the README's command, with this test's env file instead of docker/.env
        return [*self.compose, "-f", "docker/compose.yaml", "--env-file", str(self.env_file)]

    def run(self, *cli: str, timeout: float = 900) -> subprocess.CompletedProcess:
        """`docker compose ... run --rm pgservice CLI...` (-T: no terminal here)."""
        start = time.monotonic()
        proc = sh([*self.args(), "run", "--rm", "-T", "pgservice", *cli], timeout, check=False)
        self.timings[f"run {cli[0]} {len(self.timings)}"] = time.monotonic() - start
        saved = self.save(f"run-{len(self.timings)}-{cli[0]}", proc.stdout, proc.stderr)
        log(f"run --rm pgservice {' '.join(cli)} -> {proc.returncode} in {time.monotonic() - start:.0f} s ({saved})")
        return proc

    def save(self, name: str, stdout: str, stderr: str = "") -> Path:
        path = self.root / "logs" / f"{name}.log"
        path.parent.mkdir(exist_ok=True)
        path.write_text(f"{stdout}\n----- stderr -----\n{stderr}")
        return path

    def up(self) -> None:
        sh([*self.args(), "up", "-d", "--scale", "ray-worker=2"], 600)
        self.wait_healthy()

    def wait_healthy(self, timeout: float = 300) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                if requests.get(f"{self.uri}/health", timeout=3).status_code == 200 and len(self.ray_nodes()) == 3:
                    return
            except requests.RequestException:
                pass
            time.sleep(2)
        raise AssertionError(f"the stack did not come up within {timeout} s:\n{self.logs()[-6000:]}")

    def containers(self, service: str) -> list[str]:
        out = sh(["docker", "ps", "-q", "--filter", f"label=com.docker.compose.project={self.project}",
                  "--filter", f"label=com.docker.compose.service={service}"], 60).stdout
        return [c for c in out.split() if c]

    def node_id(self, container: str) -> str:
        out = sh(["docker", "exec", container, "sh", "-c", "ls /tmp/ray/session_latest"], 60).stdout
        ids = {line.rsplit("_", 1)[-1] for line in out.split() if line.startswith("metrics_agent_port_")}
        assert len(ids) == 1, out
        return ids.pop()

    def ray_nodes(self) -> dict[str, str]:
        """node id -> container, for the head and the workers that run now."""
        nodes = {}
        for service in ("ray-head", "ray-worker"):
            for c in self.containers(service):
                try:
                    nodes[self.node_id(c)] = c
                except AssertionError:
                    pass
        return nodes

    def logs(self) -> str:
        return sh([*self.args(), "logs", "--no-color", "--tail", "300"], 120, check=False).stdout

    def down(self, volumes: bool) -> None:
        sh([*self.args(), "--profile", "cli", "down", *(["-v"] if volumes else []), "--remove-orphans"], 300,
           check=False)


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    if os.environ.get("PGSERVICE_COMPOSE_TEST") == "0":
        pytest.skip("PGSERVICE_COMPOSE_TEST=0")
    t0 = time.monotonic()
    started = sh(["scripts/ensure-docker.sh"], 1800).stdout.split()
    dockerd = int(started[1]) if started[:1] == ["started"] else None
    s = Stack(tmp_path_factory.mktemp("compose"))
    saved = {k: os.environ.get(k) for k in ("MLFLOW_TRACKING_USERNAME", "MLFLOW_TRACKING_PASSWORD")}
    try:
        s.write_env(base_images())
        t = time.monotonic()
        sh(["scripts/compose-build.sh"], 1800, env={**os.environ, "COMPOSE_FILE_ARGS": " ".join(s.args()[len(
            s.compose):])})
        s.timings["build"] = time.monotonic() - t
        t = time.monotonic()
        s.up()
        s.timings["up"] = time.monotonic() - t
        os.environ["MLFLOW_TRACKING_USERNAME"], os.environ["MLFLOW_TRACKING_PASSWORD"] = s.admin
        log(f"set-up {time.monotonic() - t0:.0f} s ({s.timings})")
        yield s
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        if s.env_file.exists():
            log(f"services' logs: {s.save('services', s.logs())}")
        s.down(volumes=True)
        if dockerd:
            os.kill(dockerd, 15)
        log(f"compose test wall time {time.monotonic() - t0:.0f} s; steps {json.dumps(s.timings)}")


def client(stack):
    from mlflow import MlflowClient

    return MlflowClient(stack.uri)


def said(proc) -> str:
    """What a failed run said, without Ray's raylet state dumps, and the services' logs."""
    text = "\n".join(line for line in (proc.stdout + "\n" + proc.stderr).splitlines() if "[state-dump]" not in line)
    return text[-6000:]


def runs_of(stack, experiment: str):
    c = client(stack)
    exp = c.get_experiment_by_name(experiment)
    assert exp is not None, experiment
    return c.search_runs([exp.experiment_id], max_results=1000)


@pytest.mark.timeout(2400)  # the first test also pays for the module's set-up (the build)
def test_login_is_required(stack):
    search = f"{stack.uri}/api/2.0/mlflow/experiments/search?max_results=5"
    assert requests.get(f"{stack.uri}/health", timeout=10).status_code == 200  # the health check needs none
    assert requests.get(search, timeout=10).status_code == 401
    assert requests.get(search, auth=(stack.admin[0], "wrong-password-123"), timeout=10).status_code == 401
    assert requests.get(search, auth=stack.admin, timeout=10).status_code == 200
    # the UI's host header check: only the published name is allowed
    assert requests.get(search, auth=stack.admin, headers={"Host": "evil.example:80"}, timeout=10).status_code != 200
    # a second login, kept in the PostgreSQL user store (checked again after down/up)
    made = requests.post(f"{stack.uri}/api/2.0/mlflow/users/create", auth=stack.admin, timeout=10,
                         json={"username": "reader", "password": "reader-password-1234"})
    assert made.status_code == 200, made.text
    assert requests.get(search, auth=("reader", "reader-password-1234"), timeout=10).status_code == 200


@pytest.mark.timeout(900)
def test_sweep_runs_on_several_nodes_tracked_behind_the_login(stack):
    nodes = stack.ray_nodes()
    assert len(nodes) == 3, nodes
    proc = stack.run("tune", *SWEEP, "--budget", "200", "--num-samples", "4", "--name", "sweep1",
                     "--experiment", "compose-sweep",
                     "--output", "reports/sweep1.json")
    assert proc.returncode == 0, said(proc)
    out_file = stack.reports / "sweep1.json"
    assert out_file.stat().st_uid == HOST_UID  # the host's reports/, owned by the directory's owner
    out = json.loads(out_file.read_text())
    assert len(out["trials"]) == 4 and all(t["status"] == "TERMINATED" for t in out["trials"])
    runs = runs_of(stack, "compose-sweep")
    trials = [r for r in runs if r.data.tags.get("pgservice.kind") == "trial"]
    reps = [r for r in runs if r.data.tags.get("pgservice.kind") == "repetition"]
    assert len(trials) == 4 and len(reps) == 4 and len(runs) == 9, [r.data.tags.get("pgservice.kind") for r in runs]
    assert all(r.info.status == "FINISHED" for r in runs), [r.info.status for r in runs]
    used = {t.data.tags["pgservice.node_id"] for t in trials}
    log(f"sweep1 trials on {len(used)} nodes")
    assert len(used) >= 2 and used <= set(nodes), (used, nodes)
    # models: downloadable through the server (proxied artifacts) and usable
    import mlflow

    mlflow.set_tracking_uri(stack.uri)
    for rep in reps:
        assert episodes_of(client(stack), rep.info.run_id) == list(range(200))
        local = Path(mlflow.artifacts.download_artifacts(rep.data.tags["model_uri.actor"],
                                                         dst_path=str(stack.root / rep.info.run_id)))
        assert any(p.name == "model.pt2" and p.stat().st_size > 0 for p in local.rglob("*")), list(local.rglob("*"))
    import torch

    from tests.own_models import assert_is_the_runs_model

    actor = mlflow.pytorch.load_model(reps[0].data.tags["model_uri.actor"])
    with torch.no_grad():
        assert actor(torch.zeros(3, 4)).shape == (3, 2)
    # the repetition's own actor: its set trained again here gives the same outputs (the
    # image's torch is the host's 2.13.0 CPU build; the tolerance is tests/own_models.py's)
    assert_is_the_runs_model(reps[0], actor, observations=torch.zeros(3, 4).numpy())
    # the registry entry
    versions = client(stack).search_model_versions(f"name='{MODEL}'")
    assert versions and out["registered_model"]["name"] == MODEL
    assert {v.run_id for v in versions} <= {r.info.run_id for r in runs}


@pytest.mark.timeout(900)
def test_every_node_has_the_envs_physics_mujoco_and_box2d(stack):
    """The image's default extras (box2d, mujoco): a sweep on a MuJoCo env whose trials run on
    the Ray workers, and a LunarLander (Box2D) run in the CLI container."""
    proc = stack.run("tune", "--env", "InvertedPendulum-v5", "--algo", "actor-critic", "--num-samples", "2",
                     "--repetitions", "1", "--budget", "100", "--validation-episodes", "20", "--no-progress",
                     "--no-log-models", "--name", "envs1", "--experiment", "compose-envs",
                     "--output", "reports/envs1.json")
    assert proc.returncode == 0, said(proc)
    out = json.loads((stack.reports / "envs1.json").read_text())
    assert len(out["trials"]) == 2 and all(t["status"] == "TERMINATED" for t in out["trials"]), out["trials"]
    trials = [r for r in runs_of(stack, "compose-envs") if r.data.tags.get("pgservice.kind") == "trial"]
    assert {t.data.params["env"] for t in trials} == {"InvertedPendulum-v5"}
    assert {t.data.tags["pgservice.node_id"] for t in trials} <= set(stack.ray_nodes())
    proc = stack.run("train", "--env", "LunarLander-v3", "--algo", "actor-critic", "--repetitions", "1",
                     "--budget", "100",
                     "--no-progress", "--no-log-models", "--experiment", "compose-envs-train")
    assert proc.returncode == 0, said(proc)
    runs = runs_of(stack, "compose-envs-train")  # the set's run and its repetition's
    assert len(runs) == 2
    assert all(r.data.params["env"] == "LunarLander-v3" and r.info.status == "FINISHED" for r in runs)


@pytest.mark.timeout(900)
def test_ablation_and_report_reach_the_host_and_the_server(stack):
    proc = stack.run("reproduce-ablation", "--repetitions", "1", "--budget", "100", "--no-progress", "--name",
                     "ablation1", "--experiment", "compose-ablation")
    assert proc.returncode == 0, said(proc)
    host = stack.reports / "compose-ablation"
    assert (host / "report.md").is_file() and (host / "ablation.json").is_file()
    assert all(p.stat().st_uid == HOST_UID for p in [host, *host.rglob("*")])
    runs = runs_of(stack, "compose-ablation")
    assert all(r.info.status == "FINISHED" for r in runs), [r.info.status for r in runs]
    variants = [r for r in runs if r.data.tags.get("variant")]
    assert len({r.data.tags["variant"] for r in variants}) == 4
    parent = next(r for r in runs if not r.data.tags.get("mlflow.parentRunId"))
    import mlflow

    mlflow.set_tracking_uri(stack.uri)
    got = Path(mlflow.artifacts.download_artifacts(run_id=parent.info.run_id, artifact_path="report",
                                                   dst_path=str(stack.root / "ablation-report")))
    names = {p.name for p in got.rglob("*") if p.is_file()}
    assert {"report.md", "ablation.json", "validation.png", "curves_all.png"} <= names, names
    assert (got / "report.md").read_text() == (host / "report.md").read_text()
    reps = [r for r in runs if r.data.tags.get("pgservice.kind") == "repetition"]
    assert len(reps) == 4 and all("model_uri.actor" in r.data.tags for r in reps)
    critic = next(r.data.tags["model_uri.critic"] for r in reps if "model_uri.critic" in r.data.tags)
    local = Path(mlflow.artifacts.download_artifacts(critic, dst_path=str(stack.root / "critic")))
    assert any(p.name == "model.pt2" and p.stat().st_size > 0 for p in local.rglob("*"))
    # `report` rebuilds a sweep's report from the server alone (no Ray)
    proc = stack.run("report", "--experiment", "compose-sweep", "--output-dir", "reports/sweep1-report")
    assert proc.returncode == 0, said(proc)
    assert (stack.reports / "sweep1-report" / "report.md").stat().st_uid == HOST_UID
    assert json.loads((stack.reports / "sweep1-report" / "sweep.json").read_text())


def running_trial_nodes(stack, experiment: str, committed: bool = False) -> dict[str, str]:
    """trial id -> node id of the trial runs RUNNING now (with committed: that have committed
    a checkpoint's writes, i.e. a retry has a checkpoint to start from)."""
    c = client(stack)
    exp = c.get_experiment_by_name(experiment)
    if exp is None:
        return {}
    return {r.data.tags.get("trial_id"): r.data.tags["pgservice.node_id"]
            for r in c.search_runs([exp.experiment_id], "tags.`pgservice.kind` = 'trial'", max_results=100)
            if r.info.status == "RUNNING" and "pgservice.node_id" in r.data.tags
            and (not committed or int(r.data.tags.get("pgservice.committed_update", "0")) > 0)}


@pytest.mark.timeout(1200)
def test_a_killed_worker_s_trial_is_retried_on_another_node(stack):
    nodes = stack.ray_nodes()
    workers = {n: c for n, c in nodes.items() if c in stack.containers("ray-worker")}
    assert len(workers) == 2
    # Trials long enough on a fast machine too (three repetitions each), killed once one on a
    # worker has committed a checkpoint, whenever that is.
    cmd = [*stack.args(), "run", "--rm", "-T", "pgservice", "tune", *SWEEP, "--repetitions", "3", "--budget", "1500",
           "--num-samples", "3", "--checkpoint-seconds", "5", "--max-failures", "2", "--name", "sweep2",
           "--experiment", "compose-kill", "--output", "reports/sweep2.json"]
    start = time.monotonic()
    driver = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        killed, victims = None, {}
        deadline = time.monotonic() + 420
        while time.monotonic() < deadline and driver.poll() is None:
            on_workers = {t: n for t, n in running_trial_nodes(stack, "compose-kill", committed=True).items()
                          if n in workers}
            if on_workers:
                killed = next(iter(on_workers.values()))
                victims = {t for t, n in running_trial_nodes(stack, "compose-kill").items() if n == killed}
                sh(["docker", "kill", workers[killed]], 60)
                log(f"docker kill {workers[killed][:12]} (node {killed[:8]}) holding trials {victims}")
                break
            time.sleep(0.5)
        assert killed, "no trial was seen running on a worker"
        output, _ = driver.communicate(timeout=900)
    finally:
        if driver.poll() is None:
            driver.kill()
            driver.communicate(timeout=60)
    stack.timings["run tune (kill)"] = time.monotonic() - start
    stack.save("run-tune-kill", output)
    assert driver.returncode == 0, "\n".join(ln for ln in output.splitlines() if "[state-dump]" not in ln)[-6000:]
    out = json.loads((stack.reports / "sweep2.json").read_text())
    assert len(out["trials"]) == 3 and all(t["status"] == "TERMINATED" for t in out["trials"]), out["trials"]
    by_id = {t["trial_id"]: t for t in out["trials"]}
    for trial in victims:
        assert by_id[trial]["node_id"] != killed and by_id[trial]["node_id"] in nodes, (trial, by_id[trial], killed)
        assert all(r["status"] in ("solved", "failed") and r["train_episodes"] > 0
                   for r in by_id[trial]["repetitions"])
    runs = runs_of(stack, "compose-kill")
    trials = [r for r in runs if r.data.tags.get("pgservice.kind") == "trial"]
    assert len(trials) == 3 and all(r.info.status == "FINISHED" for r in runs), [(r.data.tags.get(
        "pgservice.kind"), r.info.status) for r in runs]
    state = sh(["docker", "inspect", "-f", "{{.State.Status}} restarts={{.RestartCount}}", workers[killed]], 60,
               check=False).stdout.strip()
    log(f"sweep2: trials {victims} moved off node {killed[:8]} to {[by_id[t]['node_id'][:8] for t in victims]}"
        f" (nodes: {[n[:8] for n in nodes]}; the killed container now: {state})")


@pytest.mark.timeout(900)
def test_down_and_up_keep_every_run_and_login(stack):
    c = client(stack)
    before = {}
    for exp in c.search_experiments():
        for r in c.search_runs([exp.experiment_id], max_results=1000):
            before[r.info.run_id] = r.info.status
    assert len(before) >= 20
    models = {v.version for v in c.search_model_versions(f"name='{MODEL}'")}
    stack.down(volumes=False)
    assert not stack.containers("mlflow") and not stack.containers("postgres")
    start = time.monotonic()
    stack.up()
    stack.timings["up again"] = time.monotonic() - start
    after = {}
    for exp in c.search_experiments():
        for r in c.search_runs([exp.experiment_id], max_results=1000):
            after[r.info.run_id] = r.info.status
    assert after == before
    assert {v.version for v in c.search_model_versions(f"name='{MODEL}'")} == models
    search = f"{stack.uri}/api/2.0/mlflow/experiments/search?max_results=5"
    assert requests.get(search, timeout=10).status_code == 401
    assert requests.get(search, auth=stack.admin, timeout=10).status_code == 200
    assert requests.get(search, auth=("reader", "reader-password-1234"), timeout=10).status_code == 200
