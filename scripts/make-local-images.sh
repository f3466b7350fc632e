#!/usr/bin/env bash
# Make the compose stack's base images locally from Debian's packages, for machines where no
# image registry answers (docker pull fails). Needs root, debootstrap and a running dockerd.
#
#   pgservice-local/debian:bookworm   debootstrap --variant=minbase bookworm, docker import
#   pgservice-local/python:3.11       Debian's Python 3.11 in a venv on PATH   (PYTHON_IMAGE)
#   pgservice-local/postgres:15       Debian's PostgreSQL 15, official-style entrypoint (POSTGRES_IMAGE)
#
# Then build and run the stack with them (docker/.env or the environment):
#   PYTHON_IMAGE=pgservice-local/python:3.11 POSTGRES_IMAGE=pgservice-local/postgres:15
#
# Idempotent: an image that exists is kept; --force makes all three again.
# DEBIAN_MIRROR (default http://deb.debian.org/debian) is where debootstrap and apt fetch.
set -euo pipefail
cd "$(dirname "$0")/.."
force=0
[ "${1:-}" = --force ] && force=1
mirror=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
DEBIAN_IMAGE=pgservice-local/debian:bookworm
have() { [ "$force" = 0 ] && docker image inspect "$1" >/dev/null 2>&1; }

if ! have "$DEBIAN_IMAGE"; then
  command -v debootstrap >/dev/null || { echo "make-local-images: debootstrap is not installed (apt-get install debootstrap)" >&2; exit 2; }
  root=$(mktemp -d /var/tmp/pgservice-bookworm.XXXXXX)
  trap 'rm -rf "$root"' EXIT
  echo "make-local-images: debootstrap bookworm into $root" >&2
  debootstrap --variant=minbase bookworm "$root" "$mirror" >"$root.log" 2>&1 \
    || { tail -20 "$root.log" >&2; exit 1; }
  rm -f "$root.log"
  # apt inside the image fetches from the same mirror; no caches or docs kept
  echo "deb $mirror bookworm main" > "$root/etc/apt/sources.list"
  rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
  tar -C "$root" -c . | docker import - "$DEBIAN_IMAGE" >/dev/null
  rm -rf "$root"
  trap - EXIT
fi
for image in python:3.11 postgres:15; do
  name=${image%%:*}
  if ! have "pgservice-local/$image"; then
    echo "make-local-images: building pgservice-local/$image" >&2
    docker build --network host -q --build-arg DEBIAN_IMAGE="$DEBIAN_IMAGE" -t "pgservice-local/$image" \
      -f "docker/local/$name.Dockerfile" docker/local >/dev/null
  fi
done
docker image ls --format '{{.Repository}}:{{.Tag}} {{.Size}}' | grep '^pgservice-local/' >&2
