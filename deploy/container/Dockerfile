# The legfarm CLI (worker, coordinator, recorder, router) in one image. Build from the repository root:
#   podman build -f deploy/container/Dockerfile -t legfarm .     (or docker build ...)
# and run a worker on any host:
#   podman run --rm --network host legfarm worker --connect tcp/ROUTER:7447
FROM docker.io/library/python:3.11-slim

# PyBullet has wheels for x86-64 Linux; elsewhere pip builds it and needs a compiler
RUN apt-get update && apt-get install -y --no-install-recommends build-essential \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/legfarm
COPY pyproject.toml README.md ./
COPY farm farm
COPY coordinator coordinator
COPY worker worker
COPY sim sim
COPY configs configs
RUN pip install --no-cache-dir . && apt-get purge -y build-essential && apt-get autoremove -y
# runs and records go here (mount a volume)
WORKDIR /data
ENTRYPOINT ["farm"]
CMD ["worker", "--help"]
