#!/usr/bin/env bash
# Build the compose stack's image (pgservice:latest) with the host's pip configuration, the way
# scripts/bootstrap.sh installs on the host: the local indexes pip is configured with (and the
# CPU torch wheel in them) are served read-only on 127.0.0.1 for the build's duration, and the
# build (network: host) gets them as PIP_INDEX_URL / PIP_EXTRA_INDEX_URL / PIP_FIND_LINKS, and
# pip's CA bundle (`cert`, e.g. a proxy's CA) as PIP_CERT_URL.
#
#   scripts/compose-build.sh [extra compose build arguments]
#
# Uses `docker compose` (v2) when it is there, else `docker-compose` (v1.29). COMPOSE_FILE_ARGS
# overrides the default `-f docker/compose.yaml --env-file docker/.env`.
set -euo pipefail
cd "$(dirname "$0")/.."
if docker compose version >/dev/null 2>&1; then compose=(docker compose); else compose=(docker-compose); fi
read -r -a files <<< "${COMPOSE_FILE_ARGS:--f docker/compose.yaml --env-file docker/.env}"
fifo=$(mktemp -u /tmp/pgservice-pip.XXXXXX)
mkfifo "$fifo"
# a fixed port: the build arguments stay the same from build to build, so do the cached layers
python3 scripts/pip-index-proxy.py --seconds "${PGSERVICE_BUILD_SECONDS:-3600}" \
  --port "${PGSERVICE_PIP_PROXY_PORT:-47231}" > "$fifo" &
proxy=$!
trap 'kill "$proxy" 2>/dev/null; rm -f "$fifo"' EXIT
exec 3< "$fifo"
for _ in 1 2 3 4; do
  IFS= read -r line <&3
  eval "export $line"   # PIP_*=<shell-quoted value>, printed by pip-index-proxy.py
done
echo "compose-build: pip for the build: index $PIP_INDEX_URL; extra ${PIP_EXTRA_INDEX_URL:-none}; find-links ${PIP_FIND_LINKS:-none}" >&2
"${compose[@]}" "${files[@]}" build "$@" mlflow
