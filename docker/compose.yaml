# pgservice on one Docker host: PostgreSQL, an MLflow server, a Ray head and Ray workers.
#
#   cp docker/.env.example docker/.env     # then set the secrets in docker/.env
#   docker compose -f docker/compose.yaml --env-file docker/.env up -d --build --scale ray-worker=2
#   docker compose -f docker/compose.yaml --env-file docker/.env run --rm pgservice tune --algo reinforce
#   MLflow UI: http://127.0.0.1:5000    Ray dashboard: http://127.0.0.1:8265
#
# Nothing is published beyond 127.0.0.1; PostgreSQL is not published at all.
name: pgservice

x-image: &image
  image: pgservice:latest

x-ray-env: &ray-env
  RAY_AUTH_MODE: token
  RAY_AUTH_TOKEN: ${RAY_AUTH_TOKEN:?set RAY_AUTH_TOKEN in docker/.env}

services:
  postgres:
    image: postgres:16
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
      args:
        TORCH_INDEX_URL: ${TORCH_INDEX_URL:-}
    command:
      - mlflow
      - server
      - --backend-store-uri
      - postgresql+psycopg2://mlflow:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in docker/.env}@postgres:5432/mlflow
      - --artifacts-destination
      - /mlartifacts
      - --serve-artifacts
      - --host
      - 0.0.0.0
      - --port
      - "5000"
      - --allowed-hosts
      - mlflow:5000,localhost:5000,127.0.0.1:5000
    depends_on:
      postgres:
        condition: service_healthy
    ports:
      - "127.0.0.1:5000:5000"
    volumes:
      - mlartifacts:/mlartifacts
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:5000/health', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 30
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
      - --block
    environment:
      <<: *ray-env
    ports:
      - "127.0.0.1:8265:8265"
    volumes:
      - tune:/tune
    shm_size: 2gb
    healthcheck:
      test: ["CMD", "ray", "status", "--address=127.0.0.1:6379"]
      interval: 10s
      timeout: 10s
      retries: 30
    restart: unless-stopped

  ray-worker:
    <<: *image
    command:
      - ray
      - start
      - --address=ray-head:6379
      - --num-cpus=${RAY_WORKER_CPUS:-2}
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

  # The CLI on the stack: `docker compose run --rm pgservice tune --algo reinforce`
  pgservice:
    <<: *image
    profiles: ["cli"]
    entrypoint: ["pgservice"]
    command: ["--help"]
    environment:
      <<: *ray-env
      RAY_ADDRESS: ray-head:6379
      MLFLOW_TRACKING_URI: http://mlflow:5000
      PGSERVICE_STORAGE: /tune
    depends_on:
      mlflow:
        condition: service_healthy
      ray-head:
        condition: service_healthy
    volumes:
      - tune:/tune
      - ../reports:/home/pgservice/reports

volumes:
  pgdata:
  mlartifacts:
  tune:
