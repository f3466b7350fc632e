"""Joining a Ray cluster (`--address`) or starting a local Ray of pgservice's own."""

from __future__ import annotations

import os
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any
from urllib.parse import urlparse

from pgservice.errors import ConfigError, one_line

# What a trial's worker imports before its first trial (torch alone is ~2 s): a local Ray
# has its workers import these when they start, at ray.init, so the first trials find them
# there (Ray's preload_python_modules; a `ray start` cluster sets RAY_preload_python_modules,
# docker/compose.yaml).
WORKER_PRELOAD = ("torch", "gymnasium", "pgservice.engine.trainer", "pgservice.orchestration.trial")

# A local Ray's settings. Ray starts a worker per CPU as the driver connects ("prestart"),
# which the trials then run in (trials_in_prestarted_workers). An idle worker is killed after
# a second when more are idle than the CPUs not reserved, and Tune reserves its trials' CPUs
# (placement groups) before it creates their actors: the prestarted workers, idle since they
# started, were killed then and new ones started in their place. A minute instead.
# Set as Ray's environment overrides of its system config (RAY_<name>), as a `ray start`
# cluster takes them (docker/compose.yaml): ray.init's `_system_config` is "testing only".
LOCAL_RAY_ENV = {"RAY_preload_python_modules": ",".join(WORKER_PRELOAD),
                 "RAY_idle_worker_killing_time_threshold_ms": "60000"}

# What Tune puts in its trial actors' runtime env by default (ray.tune.execution.class_cache:
# DEFAULT_ENV_VARS). A local Ray's processes inherit the driver's environment: set here before
# ray.init, every worker has it (see trials_in_prestarted_workers).
TUNE_DEFAULT_ENV = {"PL_DISABLE_FORK": "1"}

# A local Ray's daemons a command's own single node has no use for, not started (Node's
# methods that start them): the autoscaler monitor (one fixed node: nothing to scale), the
# log monitor (log_to_driver=False: nothing reads what it forwards) and the dashboard's API
# server (include_dashboard=False: no UI, and with its HTTP frontend disabled it served no
# API either; Tune uses neither). They are ~1.7 s of CPU at every sweep's start on 2 cores,
# and ray.init waits for the API server before it starts the raylet. The address the API
# server would have published (where nothing listens, its frontend disabled) is still put in
# the GCS: the dashboard agent's event module asks for it every second, with a traceback in
# its log, until it is there. A `ray start` cluster (--address, compose) keeps all of them.
UNUSED_LOCAL_DAEMONS = ("start_monitor", "start_log_monitor", "start_api_server")

# The local Ray of pgservice's own this process started: its GCS address, and the driver's
# environment at its ray.init (what that Ray's workers have).
_LOCAL_RAY: tuple[str, dict[str, str]] | None = None


def check_ray_address(address: str | None) -> None:
    """Fail fast (one line, exit 2) when a given Ray address does not answer."""
    if not address or address in ("auto", "local"):
        return
    if address.startswith("ray://"):
        raise ConfigError("address: Ray Client (ray://) is deprecated; give the head's GCS address host:port")
    parsed = urlparse(address if "://" in address else f"tcp://{address}")
    try:
        host, port = parsed.hostname, parsed.port or 6379
    except ValueError:
        raise ConfigError(f"address: {address!r} is not host:port") from None
    if not host:
        raise ConfigError(f"address: {address!r} is not host:port")
    try:
        with socket.create_connection((host, port), timeout=3):
            pass
    except OSError as err:
        raise ConfigError(f"address: Ray cluster at {host}:{port} is unreachable ({err.strerror or err})") from None


@contextmanager
def _quiet_native_stderr() -> Iterator[None]:
    """Ray's C++ start-up lines ("Generated new authentication token ...") off, unless verbose.

    They are written to file descriptor 2 by native code, so sys.stderr cannot catch them;
    failures still surface as Python exceptions."""
    if os.environ.get("PGSERVICE_VERBOSE"):
        yield
        return
    import sys

    sys.stderr.flush()
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


def init_ray(address: str | None) -> None:
    with _quiet_native_stderr():
        _init_ray(address)


def _init_ray(address: str | None) -> None:
    import ray

    from pgservice.orchestration.ray_internals import local_init_kwargs

    if ray.is_initialized():
        return
    kwargs: dict[str, Any] = {"log_to_driver": False, "configure_logging": False}
    if address:
        host = urlparse(address if "://" in address else f"tcp://{address}").hostname or ""
        if host.startswith("127.") or host == "localhost":
            # A cluster on loopback: keep the driver there too (Ray would pick this
            # machine's other address and not find itself among the nodes).
            kwargs.update(local_init_kwargs())
        try:
            ray.init(address=address, **kwargs)
        except Exception as err:  # noqa: BLE001 - auth, version and connection failures alike
            raise ConfigError(f"address: cannot join the Ray cluster at {address}: {one_line(err)}") from None
    else:
        # address="local": a new Ray of its own, even when a `ray start` cluster runs on this
        # machine (ray.init() without an address would join that one, and refuse num_cpus).
        global _LOCAL_RAY
        for key, value in {**TUNE_DEFAULT_ENV, **LOCAL_RAY_ENV}.items():
            os.environ.setdefault(key, value)
        inherited = dict(os.environ)  # what Ray's processes, spawned by ray.init, start with
        with _unused_daemons_skipped():
            ray.init(address="local", num_cpus=os.cpu_count(), include_dashboard=False, **local_init_kwargs(),
                     **kwargs)
        _LOCAL_RAY = (ray.get_runtime_context().gcs_address, inherited)


@contextmanager
def _unused_daemons_skipped() -> Iterator[None]:
    """While a local Ray starts: Ray's Node does not start UNUSED_LOCAL_DAEMONS. A Ray whose
    Node lacks one of those methods starts them all."""
    try:
        from ray._private.node import Node
    except ImportError:
        yield
        return
    saved = {name: Node.__dict__.get(name) for name in UNUSED_LOCAL_DAEMONS}
    if any(not callable(method) for method in saved.values()):
        yield
        return

    def not_started(self, *args, **kwargs) -> None:
        return None

    def address_only(self, *args, **kwargs) -> None:
        try:
            from ray._private import ray_constants

            port = self._ray_params.dashboard_port or ray_constants.DEFAULT_DASHBOARD_PORT  # as Ray's services
            address = f"{self._ray_params.dashboard_host}:{port}"
            self.get_gcs_client().internal_kv_put(ray_constants.DASHBOARD_ADDRESS.encode(), address.encode(), True,
                                                  namespace=ray_constants.KV_NAMESPACE_DASHBOARD)
        except Exception:  # noqa: BLE001 - only the agent's log is quieter for it
            pass

    for name in saved:
        setattr(Node, name, address_only if name == "start_api_server" else not_started)
    try:
        yield
    finally:
        for name, method in saved.items():
            setattr(Node, name, method)


def _local_ray_env() -> dict[str, str] | None:
    """The driver's environment at ray.init, if the Ray this process is connected to is the
    local one init_ray started; else None."""
    import ray

    if _LOCAL_RAY is None or not ray.is_initialized() or ray.get_runtime_context().gcs_address != _LOCAL_RAY[0]:
        return None
    return _LOCAL_RAY[1]


@contextmanager
def trials_in_prestarted_workers() -> Iterator[bool]:
    """While Tune runs trials on a local Ray of pgservice's own: the trial actors without a
    runtime env of their own, so they run in the workers Ray starts (and has import
    WORKER_PRELOAD) as the driver connects, ~1.5 s before Tune asks for them.

    Tune gives each trial actor `runtime_env={"env_vars": ...}`: its DEFAULT_ENV_VARS and the
    driver's values of ENV_VARS_TO_PROPAGATE. Ray starts workers for that runtime env anew
    (a worker of the default env is never handed to it), and Ray's own prestarted workers,
    which imported torch beside them, are killed idle. On a local Ray every worker inherits
    the environment the driver had at ray.init, so those variables are already there with
    the same values: only then (checked here, variable by variable) Tune is told to pass
    none, for the duration. Otherwise (a joined cluster, a value changed since ray.init, or a
    Tune whose class cache is not as read here), Tune's own runtime env is kept. Yields
    whether the trials run in the prestarted workers."""
    env = _local_ray_env()
    try:
        from ray.tune.execution import class_cache
        defaults, propagate = class_cache.DEFAULT_ENV_VARS, class_cache.ENV_VARS_TO_PROPAGATE
        passed = {**defaults, **{k: os.environ[k] for k in propagate if k in os.environ}}
    except (ImportError, AttributeError, TypeError):
        env = None
    if env is None or any(env.get(k) != v for k, v in passed.items()) or any(
            k in env and k not in os.environ for k in propagate):  # a variable unset since ray.init
        yield False
        return
    class_cache.DEFAULT_ENV_VARS, class_cache.ENV_VARS_TO_PROPAGATE = {}, frozenset()
    try:
        yield True
    finally:
        class_cache.DEFAULT_ENV_VARS, class_cache.ENV_VARS_TO_PROPAGATE = defaults, propagate


def shutdown_ray() -> None:
    """ray.shutdown() at the end of a command, without its idle waits (~1.5 s of each sweep).

    Ray's exit hook sleeps 0.5 s before its shutdown; called here, it does not. And a local
    Ray's autoscaler monitor, terminated after the GCS it reports to, hangs in its signal
    handler until Ray kills it a second later: it is killed first (a single node of
    pgservice's own has nothing to autoscale or keep). A local Ray started without it
    (UNUSED_LOCAL_DAEMONS) has none to kill; this is for one whose Ray started it anyway. A
    joined cluster is only left."""
    import ray

    if not ray.is_initialized():
        return
    try:
        from ray._private import ray_constants, worker

        node = worker._global_node
        if node is not None and node.is_head():
            node._kill_process_type(ray_constants.PROCESS_TYPE_MONITOR, check_alive=False, allow_graceful=False,
                                    wait=True)
    except (ImportError, AttributeError):  # another Ray: its own shutdown, waits and all
        pass
    ray.shutdown()
    global _LOCAL_RAY
    _LOCAL_RAY = None


def cluster_cpus() -> int:
    import ray

    return max(1, int(ray.cluster_resources().get("CPU", 1)))
