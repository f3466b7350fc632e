#!/usr/bin/env python3
"""Give an image build the host's pip configuration, the way scripts/bootstrap.sh uses it.

pip on this project's machines reads local indexes (file:// URLs and --find-links
directories: the CPU torch wheel lies there). A `docker build` cannot see the host's files,
but with `--network host` it reaches the host's loopback: this serves each local index
directory read-only on 127.0.0.1 (an ephemeral port) and prints the pip settings rewritten
to those URLs, as shell assignments:

    PIP_INDEX_URL=...  PIP_EXTRA_INDEX_URL=...  PIP_FIND_LINKS=...  PIP_CERT_URL=...

then keeps serving until killed, its parent process ends, or --seconds pass. Remote URLs are passed on as they
are. pip's `cert` (the CA bundle it trusts, e.g. a proxy's CA) is served too, as
PIP_CERT_URL: the build fetches it into a file for PIP_CERT. Used by scripts/compose-build.sh; pip's settings come from `pip config list` and the
PIP_* environment (the environment wins, as in pip).
"""

from __future__ import annotations

import argparse
import functools
import http.server
import os
import shlex
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from urllib.parse import unquote, urlparse

KEYS = {"index-url": "PIP_INDEX_URL", "extra-index-url": "PIP_EXTRA_INDEX_URL", "find-links": "PIP_FIND_LINKS",
        "cert": "PIP_CERT"}


def pip_settings() -> dict[str, list[str]]:
    out = subprocess.run([sys.executable, "-m", "pip", "config", "list"], capture_output=True, text=True).stdout
    found: dict[str, dict[int, list[str]]] = {k: {} for k in KEYS}
    # later files override earlier ones: global < user < site < env; keep the last seen
    for order, line in enumerate(out.splitlines()):
        key, _, value = line.partition("=")
        name = key.rsplit(".", 1)[-1]
        if name in KEYS:
            found[name][order] = value.strip().strip("'\"").split()
    settings = {k: (v[max(v)] if v else []) for k, v in found.items()}
    settings["index-url"] = settings["index-url"] or ["https://pypi.org/simple"]  # pip's default
    for name, env in KEYS.items():
        if os.environ.get(env):
            settings[name] = os.environ[env].split()
    return settings


def local_dir(entry: str) -> Path | None:
    parsed = urlparse(entry)
    if parsed.scheme == "file":
        return Path(unquote(parsed.path))
    if not parsed.scheme and entry.startswith("/"):
        return Path(entry)
    return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3600, help="stop serving after this long")
    parser.add_argument("--port", type=int, default=0,
                        help="port on 127.0.0.1 (a fixed one keeps the build's URLs, and so Docker's layer "
                             "cache, the same from build to build); when taken, an ephemeral one")
    args = parser.parse_args()
    settings = pip_settings()
    root = Path(tempfile.mkdtemp(prefix="pgservice-pip-"))
    rewritten: dict[str, list[str]] = {}
    paths: list[tuple[str, str]] = []
    cert = settings.pop("cert")
    for name, entries in settings.items():
        rewritten[name] = []
        for entry in entries:
            path = local_dir(entry)
            if path is None:
                rewritten[name].append(entry)
                continue
            if not path.exists():
                continue
            slot = f"d{len(paths)}"
            # a PEP 503 index links its files relatively (../../files/...): serve its parent
            base, leaf = (path.parent, path.name) if name != "find-links" else (path, "")
            (root / slot).symlink_to(base)
            paths.append((slot, str(base)))
            rewritten[name].append(f"__BASE__/{slot}/{leaf}".rstrip("/") + "/")
    cert_url = ""
    if cert and Path(cert[0]).is_file():
        (root / "cert.pem").symlink_to(Path(cert[0]).resolve())
        cert_url = "__BASE__/cert.pem"

    class Quiet(http.server.SimpleHTTPRequestHandler):
        def log_message(self, *args, **kwargs) -> None:
            pass

    handler = functools.partial(Quiet, directory=str(root))
    try:
        server = http.server.ThreadingHTTPServer(("127.0.0.1", args.port), handler)
    except OSError:
        server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    base = f"http://127.0.0.1:{server.server_address[1]}"
    for name, env in KEYS.items():
        if name in rewritten:
            value = " ".join(e.replace("__BASE__", base) for e in rewritten[name])
            print(f"{env}={shlex.quote(value)}")
    print(f"PIP_CERT_URL={shlex.quote(cert_url.replace('__BASE__', base))}")
    sys.stdout.flush()
    timer = threading.Timer(args.seconds, server.shutdown)
    timer.daemon = True
    timer.start()
    parent = os.getppid()

    def orphaned() -> None:  # the build that started this is gone: stop serving
        while os.getppid() == parent:
            time.sleep(2)
        server.shutdown()

    threading.Thread(target=orphaned, daemon=True).start()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    try:
        server.serve_forever()
    finally:
        for child in root.iterdir():
            child.unlink()
        root.rmdir()


if __name__ == "__main__":
    main()
