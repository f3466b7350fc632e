#!/bin/bash
# The compose `mlflow` service: MLflow's basic-auth app with its user store on the stack's
# PostgreSQL. Writes the auth config (MLFLOW_AUTH_CONFIG_PATH) from the environment, refuses
# to start without an admin password or with MLflow's old default one, turns MLflow's login
# cache on (MLFLOW_AUTH_CACHE_TTL_SECONDS, default 60; 0 turns it off), then runs "$@"
# (`mlflow server --app-name basic-auth ...`).
set -euo pipefail
say() { echo "mlflow-entrypoint: $*" >&2; }
: "${MLFLOW_AUTH_DATABASE_URI:?set MLFLOW_AUTH_DATABASE_URI (the user store)}"
: "${MLFLOW_AUTH_CONFIG_PATH:=/tmp/mlflow-auth/basic_auth.ini}"
password=${MLFLOW_ADMIN_PASSWORD:-}
if [ -z "$password" ]; then
  say "refusing to start: MLFLOW_ADMIN_PASSWORD is not set (docker/.env)"; exit 2
fi
if [ "$password" = password1234 ]; then
  say "refusing to start: MLFLOW_ADMIN_PASSWORD is MLflow's old default admin password"; exit 2
fi
if [ "${#password}" -lt 12 ]; then
  say "refusing to start: MLFLOW_ADMIN_PASSWORD must be at least 12 characters (MLflow's rule)"; exit 2
fi
mkdir -p "$(dirname "$MLFLOW_AUTH_CONFIG_PATH")"
umask 077
cat > "$MLFLOW_AUTH_CONFIG_PATH" <<INI
[mlflow]
default_permission = ${MLFLOW_AUTH_DEFAULT_PERMISSION:-READ}
database_uri = ${MLFLOW_AUTH_DATABASE_URI}
admin_username = ${MLFLOW_ADMIN_USERNAME:-admin}
authorization_function = mlflow.server.auth:authenticate_request_basic_auth
# A login's PBKDF2 check once per user, password and worker every TTL, not on every request
# (README, "Sizing the tracking server"); a changed password reaches other workers within it.
auth_cache_ttl_seconds = ${MLFLOW_AUTH_CACHE_TTL_SECONDS:-60}
INI
export MLFLOW_AUTH_CONFIG_PATH
# The UI's CSRF protection needs one secret key for all the server's workers: docker/.env's,
# or a new random one per start (UI sessions then end at a restart; API clients do not care).
if [ -z "${MLFLOW_FLASK_SERVER_SECRET_KEY:-}" ]; then
  MLFLOW_FLASK_SERVER_SECRET_KEY=$(python -c "import secrets; print(secrets.token_urlsafe(32))")
fi
export MLFLOW_FLASK_SERVER_SECRET_KEY
# MLflow reads the bootstrap password from here (only while the admin user does not exist yet:
# afterwards the user store on PostgreSQL holds it; rotate it through MLflow's API).
export MLFLOW_AUTH_ADMIN_PASSWORD="$password"
unset MLFLOW_ADMIN_PASSWORD MLFLOW_AUTH_DATABASE_URI
exec "$@"
