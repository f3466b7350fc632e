# A local stand-in for the registry's python:3.11-slim, from Debian bookworm's packages
# (Python 3.11): made by scripts/make-local-images.sh when no image registry answers.
ARG DEBIAN_IMAGE=pgservice-local/debian:bookworm
FROM ${DEBIAN_IMAGE}
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
        python3 python3-venv ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && python3 -m venv /usr/local/python \
    && ln -s /usr/local/python/bin/python /usr/local/bin/python \
    && ln -s /usr/local/python/bin/pip /usr/local/bin/pip
# Like the official image: `python` and `pip` on PATH, installs land outside Debian's packages.
ENV PATH=/usr/local/python/bin:$PATH
CMD ["python3"]
