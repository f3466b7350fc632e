#!/bin/sh
# `pip install "$@"` inside the image build, with the pip settings the build was given
# (scripts/compose-build.sh: the host's): PIP_CERT_URL, when set, is a CA bundle to trust
# (fetched into a temporary file for PIP_CERT). Unset settings are left to pip's defaults.
set -eu
if [ -n "${PIP_CERT_URL:-}" ]; then
  ca=$(mktemp)
  trap 'rm -f "$ca"' EXIT
  python -c "import sys, urllib.request; urllib.request.urlretrieve(sys.argv[1], sys.argv[2])" "$PIP_CERT_URL" "$ca"
  export PIP_CERT="$ca"
fi
for var in PIP_INDEX_URL PIP_EXTRA_INDEX_URL PIP_FIND_LINKS; do
  eval "[ -n \"\${$var:-}\" ] || unset $var"
done
pip install "$@"
