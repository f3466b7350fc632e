#!/bin/bash
# The compose `pgservice` service: `docker compose run --rm pgservice COMMAND ...`.
#
# A Ray driver must run on a Ray node, so for `tune` and `reproduce-ablation` this container
# first joins the cluster at RAY_ADDRESS as a node with no CPUs (trials never run here), runs
# `pgservice COMMAND ...` as the image's user (uid 1000, like the Ray nodes that share the
# Tune volume), then leaves the cluster (`ray stop`). What the command wrote under
# ~/reports is copied to the host's reports/ (bind-mounted at PGSERVICE_HOST_REPORTS), owned
# by whoever owns that directory on the host, whatever their uid. Exits with the command's
# status.
set -uo pipefail
say() { echo "pgservice-entrypoint: $*" >&2; }
home=/home/pgservice
host_reports=${PGSERVICE_HOST_REPORTS:-/host/reports}

if [ "$(id -u)" = 0 ]; then
  # As root: run the rest as pgservice, then hand the reports over to the host's owner.
  setpriv --reuid=pgservice --regid=pgservice --init-groups \
    env HOME="$home" USER=pgservice LOGNAME=pgservice "$0" "$@" &
  child=$!
  trap 'kill -TERM "$child" 2>/dev/null' TERM INT HUP
  status=
  while [ -z "$status" ]; do
    wait "$child"; rc=$?
    kill -0 "$child" 2>/dev/null || status=$rc   # wait returns early when a signal arrives
  done
  if [ -d "$host_reports" ] && [ -n "$(ls -A "$home/reports" 2>/dev/null)" ]; then
    owner=$(stat -c %u "$host_reports"); group=$(stat -c %g "$host_reports")
    if setpriv --reuid="$owner" --regid="$group" --clear-groups \
         cp -R --no-preserve=ownership "$home/reports/." "$host_reports/"; then
      say "reports copied to the host's reports/ (owner uid $owner)"
    else
      say "could not copy ~/reports to the host's reports/ as uid $owner"; [ "$status" = 0 ] && status=1
    fi
  fi
  exit "$status"
fi

cd "$home"
joined=0
case "${1:-}" in
  tune|reproduce-ablation)
    : "${RAY_ADDRESS:?RAY_ADDRESS (the head, host:port) is not set}"
    log=$(mktemp /tmp/ray-start.XXXXXX.log)
    if ! timeout "${PGSERVICE_RAY_JOIN_TIMEOUT:-120}" ray start --address="$RAY_ADDRESS" --num-cpus=0 \
         --disable-usage-stats >"$log" 2>&1; then
      say "cannot join the Ray cluster at $RAY_ADDRESS as a node:"; tail -20 "$log" >&2; exit 2
    fi
    joined=1 ;;
esac
# a graceful stop lets the head drop this node at once (a forced one leaves it to be found dead)
leave() {
  [ "$joined" = 1 ] || return 0
  timeout 60 ray stop --grace-period 20 >/dev/null 2>&1 || ray stop --force >/dev/null 2>&1
  joined=0
}
pgservice "$@" &
child=$!
trap 'kill -TERM "$child" 2>/dev/null' TERM INT HUP
status=
while [ -z "$status" ]; do
  wait "$child"; rc=$?
  kill -0 "$child" 2>/dev/null || status=$rc
done
leave
exit "$status"
