# One image for pgservice, the Ray head and the Ray workers: the same Python, the same Ray,
# CPU-only torch. Build from the repository root:
#   docker compose -f docker/compose.yaml build
FROM python:3.11-slim

ENV PIP_NO_CACHE_DIR=1 \
    PYTHONUNBUFFERED=1 \
    GIT_PYTHON_REFRESH=quiet

# torch first, so the project install finds it satisfied. A plain `torch` from the default
# index is the multi-GB CUDA build: set TORCH_INDEX_URL (docker/.env) to PyTorch's CPU
# wheel index to get the CPU build.
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=
RUN if [ -n "$TORCH_INDEX_URL" ]; then \
        pip install --index-url "$TORCH_INDEX_URL" "torch==${TORCH_VERSION}"; \
    else \
        pip install "torch==${TORCH_VERSION}"; \
    fi

WORKDIR /opt/pgservice
COPY pyproject.toml README.md ./
COPY pgservice ./pgservice
COPY tune_configs ./tune_configs
# [cluster]: Ray with its dashboard, which serves the Ray UI and `ray job submit` on the head.
RUN pip install ".[cluster]" "psycopg2-binary>=2.9"

# Unprivileged user; Tune's shared storage and MLflow's artifacts live on volumes.
RUN useradd --create-home --uid 1000 pgservice && mkdir -p /tune /mlartifacts /reports \
    && chown pgservice /tune /mlartifacts /reports
USER pgservice
WORKDIR /home/pgservice
ENV PGSERVICE_HOME=/home/pgservice \
    PGSERVICE_CONFIGS=/opt/pgservice/tune_configs
CMD ["pgservice", "--help"]
