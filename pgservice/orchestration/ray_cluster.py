"""Joining a Ray cluster (`--address`) or starting a local Ray of pgservice's own.

Ray's own choice of the node's address is kept: joining, the driver takes the address of the
raylet it finds on this machine (a cluster started with `--node-ip-address=127.0.0.1` too);
a local Ray takes this machine's address, as `ray start` would.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any
from urllib.parse import urlparse

from pgservice.errors import ConfigError, one_line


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

    if ray.is_initialized():
        return
    kwargs: dict[str, Any] = {"log_to_driver": False, "configure_logging": False}
    if address:
        try:
            ray.init(address=address, **kwargs)
        except Exception as err:  # noqa: BLE001 - auth, version and connection failures alike
            raise ConfigError(f"address: cannot join the Ray cluster at {address}: {one_line(err)}") from None
    else:
        # address="local": a new Ray of its own, even when a `ray start` cluster runs on this
        # machine (ray.init() without an address would join that one, and refuse num_cpus).
        ray.init(address="local", num_cpus=os.cpu_count(), include_dashboard=False, **kwargs)


def shutdown_ray() -> None:
    """ray.shutdown() at the end of a command: a local Ray of its own stopped, a joined
    cluster left (Ray's own exit hook would do the same after a 0.5 s sleep)."""
    import ray

    if ray.is_initialized():
        ray.shutdown()


def cluster_cpus() -> int:
    import ray

    return max(1, int(ray.cluster_resources().get("CPU", 1)))
