#!/usr/bin/env bash
# Set up (or refresh) the project's virtual environment in .venv: CPU torch first, then
# pgservice with its test extras and the env extras (EnvPool, Box2D, MuJoCo: the tests train
# on those envs too). Idempotent and quick when nothing changed.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
PIP=(.venv/bin/python -m pip --disable-pip-version-check -q)
# A plain `torch` requirement would pull a multi-GB CUDA build from PyPI; torch comes first,
# from pip's configured index (this project's machines hold the CPU wheel) or, when
# TORCH_INDEX_URL is set, from that index (https://download.pytorch.org/whl/cpu elsewhere).
if ! .venv/bin/python -c "import torch" >/dev/null 2>&1; then
  "${PIP[@]}" install ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"} "torch==${PGSERVICE_TORCH_VERSION:-2.13.0}"
fi
stamp=.venv/.pgservice-installed
want=$(cat pyproject.toml | sha256sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  "${PIP[@]}" install -e '.[test,envs]'
  echo "$want" > "$stamp"
fi
