# A local stand-in for the registry's postgres image, from Debian bookworm's PostgreSQL 15:
# made by scripts/make-local-images.sh when no image registry answers. Its entrypoint does
# what the official image's does for this stack: POSTGRES_USER, POSTGRES_PASSWORD and
# POSTGRES_DB initialise an empty PGDATA (/var/lib/postgresql/data); password logins only.
ARG DEBIAN_IMAGE=pgservice-local/debian:bookworm
FROM ${DEBIAN_IMAGE}
RUN mkdir -p /etc/postgresql-common/createcluster.d \
    && echo "create_main_cluster = false" > /etc/postgresql-common/createcluster.d/no-main.conf \
    && apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends postgresql-15 \
    && rm -rf /var/lib/apt/lists/*
ENV PATH=/usr/lib/postgresql/15/bin:$PATH \
    PGDATA=/var/lib/postgresql/data
COPY postgres-entrypoint.sh /usr/local/bin/docker-entrypoint.sh
ENTRYPOINT ["docker-entrypoint.sh"]
STOPSIGNAL SIGINT
EXPOSE 5432
CMD ["postgres"]
