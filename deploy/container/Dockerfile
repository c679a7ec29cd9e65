# The legfarm CLI (worker, coordinator, recorder, router) in one image. Build from the repository root:
#   podman build -f deploy/container/Dockerfile -t legfarm .        (or docker build ...)
# Without access to a container registry, make a Debian base first (deploy/container/build.sh).
# Run a worker on any host:
#   podman run --rm --network host legfarm worker --connect tcp/ROUTER:7447
ARG BASE=docker.io/library/python:3.11-slim
FROM ${BASE}

# a base without Python (a bare Debian made by debootstrap) gets Debian's, 3.11 in bookworm
RUN command -v python3 >/dev/null && python3 -m venv --help >/dev/null 2>&1 \
    || (apt-get update && apt-get install -y --no-install-recommends python3 python3-venv ca-certificates \
        && rm -rf /var/lib/apt/lists/*)
WORKDIR /opt/legfarm
COPY pyproject.toml setup.py README.md ./
COPY farm farm
COPY sim sim
COPY record record
COPY coordinator coordinator
COPY worker worker
COPY app app
COPY configs configs
# PyBullet and the rest come as wheels for x86-64 Linux; PIP_CERT: a CA bundle for a TLS-inspecting proxy.
# The compiled twins (setup.py) need gcc and Python's headers while pip builds them: installed for the
# build and removed after it (a build without them still installs, and runs the pure originals)
ARG PIP_CERT=""
RUN HEADERS=$(python3 -c "import os, sysconfig; print('' if os.path.exists(sysconfig.get_paths()['include'] + '/Python.h') else 'python3-dev')") \
    && apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev $HEADERS \
    && python3 -m venv /opt/legfarm/.venv \
    && /opt/legfarm/.venv/bin/pip install --no-cache-dir ${PIP_CERT:+--cert "$PIP_CERT"} . \
    && apt-get purge -y --auto-remove gcc libc6-dev $HEADERS && rm -rf /var/lib/apt/lists/* \
    && ln -s /opt/legfarm/.venv/bin/farm /usr/local/bin/farm
# runs and records go here (mount a volume)
WORKDIR /data
ENTRYPOINT ["farm"]
CMD ["worker", "--help"]
