#!/usr/bin/env bash
# Build the legfarm image with podman, and prove it: a worker in the container serves a short run of a
# coordinator on the host. With no container registry reachable (as on the machine this was written
# on), the base is a bare Debian bookworm made by debootstrap from the Debian mirror apt uses.
#   sudo bash deploy/container/build.sh            (from the repository root; needs podman)
set -euo pipefail
cd "$(dirname "$0")/../.."
BASE=${BASE:-docker.io/library/python:3.11-slim}
if ! podman image exists "$BASE" && ! podman pull "$BASE" 2>/dev/null; then
    BASE=localhost/legfarm-base:bookworm
    if ! podman image exists "$BASE"; then
        ROOTFS=$(mktemp -d)
        echo "no registry: making $BASE with debootstrap in $ROOTFS"
        debootstrap --variant=minbase bookworm "$ROOTFS" http://deb.debian.org/debian
        tar -C "$ROOTFS" -c . | podman import - "$BASE"
        rm -rf "$ROOTFS"
    fi
fi
podman build --network host --build-arg BASE="$BASE" -f deploy/container/Dockerfile -t legfarm .
podman run --rm legfarm --help | head -5

# the check: a coordinator here, one worker in the container, over the host's loopback
PORT=${PORT:-17461}
LOG=$(mktemp)
.venv/bin/farm coordinator --config configs/smoke.toml --listen "tcp/127.0.0.1:$PORT" --recorder inline \
    -o "$(mktemp -d)/container-check.mcap" --quiet > "$LOG" 2>&1 &
COORD=$!
podman run --rm --network host legfarm worker --connect "tcp/127.0.0.1:$PORT" --procs 1 --exit-after-run --quiet &
WORKER=$!
wait $COORD
wait $WORKER || true
cat "$LOG"
grep -q "by 1 workers" "$LOG" && echo "container check: a worker in the image served the run"
