# One image for pgservice, the MLflow server, the Ray head and the Ray workers: the same
# Python, the same Ray, CPU-only torch. Build it with scripts/compose-build.sh (it hands the
# build the host's pip configuration), or from the repository root:
#   docker compose -f docker/compose.yaml --env-file docker/.env build
#
# The Python base is a build argument: the registry's python:3.11-slim by default, or the
# local stand-in that scripts/make-local-images.sh makes from Debian's packages
# (PYTHON_IMAGE=pgservice-local/python:3.11) where no registry answers.
ARG PYTHON_IMAGE=python:3.11-slim
FROM ${PYTHON_IMAGE}

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONUNBUFFERED=1 \
    GIT_PYTHON_REFRESH=quiet

# pip's index configuration for the build only (not kept in the image's environment):
# scripts/compose-build.sh passes the host's, its local indexes served on the host's loopback
# (the build runs with the host's network), so the image gets the packages and the CPU torch
# wheel that scripts/bootstrap.sh installs on the host; PIP_CERT_URL is the CA bundle pip
# trusts there (docker/pip-install.sh fetches it for the build's pip).
ARG PIP_INDEX_URL=https://pypi.org/simple
ARG PIP_EXTRA_INDEX_URL=
ARG PIP_FIND_LINKS=
ARG PIP_CERT_URL=
COPY docker/pip-install.sh /usr/local/bin/pip-install
# torch first, so the project install finds it satisfied. A plain `torch` from PyPI is the
# multi-GB CUDA build: pip's configured index (the host's) or TORCH_INDEX_URL (e.g.
# https://download.pytorch.org/whl/cpu) serves the CPU build.
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=
RUN if [ -n "$TORCH_INDEX_URL" ]; then \
        pip-install --index-url "$TORCH_INDEX_URL" "torch==${TORCH_VERSION}"; \
    else \
        pip-install "torch==${TORCH_VERSION}"; \
    fi \
    && python -c "import torch; assert not torch.version.cuda, 'a CUDA torch: set TORCH_INDEX_URL'"

WORKDIR /opt/pgservice
# The dependencies first, from pyproject.toml alone, so that a change to the code or the README
# rebuilds only the cheap layers below (Docker's layer cache).
# [cluster]: Ray with its dashboard, which serves the Ray UI and `ray job submit` on the head.
# mlflow[auth]: the basic-auth app of the compose MLflow server (Flask-WTF).
# PGSERVICE_EXTRAS: the env extras every node gets (README: Any Gymnasium environment), by
# default the envs' physics (box2d: LunarLander; mujoco: InvertedPendulum, HalfCheetah, ...);
# "envs" adds EnvPool (~800 MB of asset packages), "" none.
ARG PGSERVICE_EXTRAS=box2d,mujoco
COPY pyproject.toml docker/requirements.py ./
RUN python requirements.py "$PGSERVICE_EXTRAS" > /tmp/requirements.txt \
    && pip-install -r /tmp/requirements.txt "mlflow[auth]" "psycopg2-binary>=2.9" && rm /tmp/requirements.txt
COPY README.md ./
COPY pgservice ./pgservice
COPY tune_configs ./tune_configs
RUN pip-install --no-deps ".[cluster${PGSERVICE_EXTRAS:+,$PGSERVICE_EXTRAS}]"

COPY docker/pgservice-entrypoint.sh /usr/local/bin/pgservice-entrypoint
COPY docker/mlflow-entrypoint.sh /usr/local/bin/mlflow-entrypoint
# Unprivileged user; Tune's shared storage and MLflow's artifacts live on volumes.
RUN useradd --create-home --uid 1000 pgservice && mkdir -p /tune /mlartifacts /home/pgservice/reports \
    && chown pgservice /tune /mlartifacts /home/pgservice/reports
USER pgservice
WORKDIR /home/pgservice
ENV PGSERVICE_HOME=/home/pgservice \
    PGSERVICE_CONFIGS=/opt/pgservice/tune_configs
CMD ["pgservice", "--help"]
