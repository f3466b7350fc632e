# pgservice on one Docker host: PostgreSQL, an MLflow server (login required), a Ray head and
# Ray workers, and the CLI. Works with Compose v2 (`docker compose`) and Debian's v1.29
# (`docker-compose`): the same arguments to either. From the repository root:
#
#   cp docker/.env.example docker/.env      # then set the secrets in docker/.env
#   scripts/compose-build.sh                # the image, with the host's pip configuration
#   docker compose -f docker/compose.yaml --env-file docker/.env up -d --scale ray-worker=2
#   docker compose -f docker/compose.yaml --env-file docker/.env run --rm pgservice tune --algo reinforce
#   MLflow UI: http://127.0.0.1:5000 (user admin)    Ray dashboard: http://127.0.0.1:8265
#
# Nothing is published beyond 127.0.0.1; PostgreSQL is not published at all. The project
# name comes from COMPOSE_PROJECT_NAME in docker/.env (v1.29 refuses a top-level `name:`).

x-image: &image
  image: pgservice:latest

x-ray-env: &ray-env
  RAY_AUTH_MODE: token
  RAY_AUTH_TOKEN: ${RAY_AUTH_TOKEN:?set RAY_AUTH_TOKEN in docker/.env}
  # trials write to MLflow from every Ray node, the driver from the pgservice service
  MLFLOW_TRACKING_URI: http://mlflow:5000
  MLFLOW_TRACKING_USERNAME: ${MLFLOW_ADMIN_USERNAME:-admin}
  MLFLOW_TRACKING_PASSWORD: ${MLFLOW_ADMIN_PASSWORD:?set MLFLOW_ADMIN_PASSWORD in docker/.env}
  # where users open the UI: the published address, not the container name in the tracking URI
  PGSERVICE_UI_URL: http://127.0.0.1:${MLFLOW_PORT:-5000}

services:
  postgres:
    # the registry's image, or the local stand-in: POSTGRES_IMAGE=pgservice-local/postgres:15
    image: ${POSTGRES_IMAGE:-postgres:16}
    environment:
      POSTGRES_USER: mlflow
      POSTGRES_DB: mlflow
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in docker/.env}
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U mlflow -d mlflow"]
      interval: 5s
      timeout: 5s
      retries: 30
    restart: unless-stopped

  mlflow:
    <<: *image
    build:
      context: ..
      dockerfile: docker/Dockerfile
      network: host
      args:
        PYTHON_IMAGE: ${PYTHON_IMAGE:-python:3.11-slim}
        PIP_INDEX_URL: ${PIP_INDEX_URL:-https://pypi.org/simple}
        PIP_EXTRA_INDEX_URL: ${PIP_EXTRA_INDEX_URL:-}
        PIP_FIND_LINKS: ${PIP_FIND_LINKS:-}
        PIP_CERT_URL: ${PIP_CERT_URL:-}
        TORCH_INDEX_URL: ${TORCH_INDEX_URL:-}
        PGSERVICE_EXTRAS: ${PGSERVICE_EXTRAS:-box2d,mujoco}
    # MLflow's basic-auth app; the entrypoint writes its config (user store on PostgreSQL)
    # and refuses an unset or default admin password
    entrypoint: ["mlflow-entrypoint"]
    command:
      - mlflow
      - server
      - --app-name
      - basic-auth
      - --backend-store-uri
      - postgresql+psycopg2://mlflow:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in docker/.env}@postgres:5432/mlflow
      - --artifacts-destination
      - /mlartifacts
      - --serve-artifacts
      - --host
      - 0.0.0.0
      - --port
      - "5000"
      # MLflow's server processes: about one per 4 trial cores of the default sweep (README,
      # "Sizing the tracking server"), on as many cores
      - --workers
      - ${MLFLOW_WORKERS:-2}
      - --allowed-hosts
      - mlflow:5000,localhost:${MLFLOW_PORT:-5000},127.0.0.1:${MLFLOW_PORT:-5000}
    environment:
      MLFLOW_AUTH_CONFIG_PATH: /tmp/mlflow-auth/basic_auth.ini
      MLFLOW_AUTH_DATABASE_URI: postgresql+psycopg2://mlflow:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in docker/.env}@postgres:5432/mlflow
      MLFLOW_ADMIN_USERNAME: ${MLFLOW_ADMIN_USERNAME:-admin}
      MLFLOW_ADMIN_PASSWORD: ${MLFLOW_ADMIN_PASSWORD:?set MLFLOW_ADMIN_PASSWORD in docker/.env}
      MLFLOW_FLASK_SERVER_SECRET_KEY: ${MLFLOW_FLASK_SERVER_SECRET_KEY:-}
      # basic-auth's login cache (auth_cache_ttl_seconds): a PBKDF2 check a user and worker per TTL
      MLFLOW_AUTH_CACHE_TTL_SECONDS: ${MLFLOW_AUTH_CACHE_TTL_SECONDS:-60}
      # MLflow's job runner (a dozen processes) serves GenAI evaluations; nothing here uses it
      MLFLOW_SERVER_ENABLE_JOB_EXECUTION: "false"
    depends_on:
      postgres:
        condition: service_healthy
    ports:
      - "127.0.0.1:${MLFLOW_PORT:-5000}:5000"
    volumes:
      - mlartifacts:/mlartifacts
    healthcheck:
      # /health answers without a login; everything else needs one
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:5000/health', timeout=3)"]
      interval: 5s
      timeout: 5s
      retries: 60
    restart: unless-stopped

  ray-head:
    <<: *image
    command:
      - ray
      - start
      - --head
      - --port=6379
      - --dashboard-host=0.0.0.0
      - --num-cpus=${RAY_HEAD_CPUS:-1}
      - --disable-usage-stats
      - --block
    environment:
      <<: *ray-env
    ports:
      - "127.0.0.1:${RAY_DASHBOARD_PORT:-8265}:8265"
    volumes:
      - tune:/tune
    shm_size: 2gb
    healthcheck:
      test: ["CMD", "ray", "status", "--address=127.0.0.1:6379"]
      interval: 5s
      timeout: 10s
      retries: 60
    restart: unless-stopped

  ray-worker:
    <<: *image
    command:
      - ray
      - start
      - --address=ray-head:6379
      - --num-cpus=${RAY_WORKER_CPUS:-2}
      - --disable-usage-stats
      - --block
    environment:
      <<: *ray-env
    depends_on:
      ray-head:
        condition: service_healthy
    volumes:
      - tune:/tune
    shm_size: 2gb
    restart: unless-stopped

  # The CLI on the stack: `docker compose run --rm pgservice tune --algo reinforce`. It joins
  # the cluster as a zero-CPU Ray node (a Ray driver must run on a node), runs the command as
  # uid 1000 and copies ~/reports to the host's reports/ as that directory's owner.
  pgservice:
    <<: *image
    profiles: ["cli"]
    user: root
    entrypoint: ["pgservice-entrypoint"]
    command: ["--help"]
    environment:
      <<: *ray-env
      RAY_ADDRESS: ray-head:6379
      PGSERVICE_STORAGE: /tune
      PGSERVICE_HOST_REPORTS: /host/reports
    depends_on:
      mlflow:
        condition: service_healthy
      ray-head:
        condition: service_healthy
    volumes:
      - tune:/tune
      # the host's reports/ (PGSERVICE_REPORTS: another host directory)
      - ${PGSERVICE_REPORTS:-../reports}:/host/reports
    shm_size: 1gb

volumes:
  pgdata:
  mlartifacts:
  tune:
