# A whole farm on one host or a swarm: router + coordinator + recorder + N workers.
#   podman compose -f deploy/container/compose.yaml up --scale worker=4     (or docker compose ...)
# The record lands in ./runs (the recorder's volume). Change the run with CONFIG (a file in configs/).
services:
  router:
    image: legfarm
    build: {context: ../.., dockerfile: deploy/container/Dockerfile}
    command: ["router", "--listen", "tcp/0.0.0.0:7447", "--no-scouting"]
    ports: ["7447:7447"]
  recorder:
    image: legfarm
    command: ["recorder", "--connect", "tcp/router:7447", "--wait", "600"]
    volumes: ["./runs:/data/runs"]
    depends_on: [router]
  coordinator:
    image: legfarm
    command: ["coordinator", "--config", "/opt/legfarm/configs/${CONFIG:-demo.toml}", "--connect",
              "tcp/router:7447", "--recorder", "remote", "--quiet"]
    depends_on: [router, recorder]
  worker:
    image: legfarm
    command: ["worker", "--connect", "tcp/router:7447", "--procs", "1"]
    depends_on: [router]
    deploy: {replicas: 2}
