#!/usr/bin/env bash
# Make sure a Docker engine answers, for the live compose test (tests/integration/
# test_compose_live.py) and for scripts/make-local-images.sh. When `docker info` fails:
# installs Debian's docker.io, docker-compose (v1.29) and debootstrap if they are missing
# (apt-get, as root), then starts dockerd as on this project's machines, which have no
# iptables and no default bridge: `dockerd --iptables=false --ip-forward=false --bridge=none`
# (storage overlay2, vfs where overlay2 fails). Compose networks, service-name DNS and
# 127.0.0.1 ports work so.
#
# Prints `started <pid>` when it started dockerd (the caller may stop it), nothing when one
# was running already. Exit status 2 when no engine can be had, with the reason on stderr.
set -euo pipefail
log=${PGSERVICE_DOCKERD_LOG:-/var/log/pgservice-dockerd.log}
say() { echo "ensure-docker: $*" >&2; }
if docker info >/dev/null 2>&1; then exit 0; fi
if [ "$(id -u)" != 0 ]; then say "no Docker engine answers and this is not root: start dockerd first"; exit 2; fi
if ! command -v dockerd >/dev/null || ! { docker compose version >/dev/null 2>&1 || command -v docker-compose >/dev/null; } \
   || ! command -v debootstrap >/dev/null; then
  say "installing docker.io docker-compose debootstrap (apt-get)"
  export DEBIAN_FRONTEND=noninteractive
  timeout 600 apt-get update -qq >/dev/null \
    && timeout 900 apt-get install -y -qq docker.io docker-compose debootstrap >/dev/null \
    || { say "apt-get could not install docker.io docker-compose debootstrap"; exit 2; }
fi
for driver in overlay2 vfs; do
  if [ -S /var/run/docker.sock ] && ! docker info >/dev/null 2>&1; then rm -f /var/run/docker.sock; fi
  setsid dockerd --iptables=false --ip-forward=false --bridge=none --storage-driver="$driver" \
    >>"$log" 2>&1 < /dev/null &
  pid=$!
  for _ in $(seq 60); do
    if docker info >/dev/null 2>&1; then echo "started $pid"; exit 0; fi
    kill -0 "$pid" 2>/dev/null || break
    sleep 1
  done
  kill "$pid" 2>/dev/null || true
  wait "$pid" 2>/dev/null || true
  say "dockerd with storage $driver did not come up (see $log)"
done
exit 2
