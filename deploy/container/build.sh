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
# chroot isolation and no cgroups: enough for a build, and it runs where crun refuses a hybrid cgroup set-up
BUILD=(podman build --isolation chroot --network host)
RUN=(podman run --rm --cgroups disabled)
# a host whose pip trusts a proxy's CA (pip.conf "cert") lends it to the build
CERT=$(sed -n 's/^cert *= *//p' /etc/pip.conf 2>/dev/null | head -n 1)
if [ -n "$CERT" ] && [ -f "$CERT" ]; then
    BUILD+=(--volume "$(dirname "$CERT")":/host-certs:ro --build-arg PIP_CERT="/host-certs/$(basename "$CERT")")
fi
"${BUILD[@]}" --build-arg BASE="$BASE" -f deploy/container/Dockerfile -t legfarm .

# Run it with podman where the OCI runtime can; where it cannot (crun refuses a host with hybrid
# cgroups, as on the machine this was written on), run the image's own files with chroot instead:
# the same programs and libraries, without the container runtime's isolation.
MNT=""
in_image() {
    if [ -n "$MNT" ]; then
        chroot "$MNT" /opt/legfarm/.venv/bin/farm "$@"
    else
        "${RUN[@]}" --network host legfarm "$@"
    fi
}
if ! "${RUN[@]}" legfarm --help > /dev/null 2>&1; then
    echo "podman cannot run containers here ($("${RUN[@]}" legfarm --help 2>&1 | tail -n 1)); using chroot into the image"
    MNT=$(podman image mount legfarm)
    mount --bind /proc "$MNT/proc" && mount --bind /dev "$MNT/dev" && mount -t tmpfs tmpfs "$MNT/tmp"
    trap 'umount "$MNT/proc" "$MNT/dev" "$MNT/tmp" 2>/dev/null; podman image unmount legfarm > /dev/null' EXIT
fi
in_image --help | head -n 5 || true

# the check: a coordinator here, one worker in the container, over the host's loopback
PORT=${PORT:-17461}
LOG=$(mktemp)
.venv/bin/farm coordinator --config configs/smoke.toml --listen "tcp/127.0.0.1:$PORT" --recorder inline \
    -o "$(mktemp -d)/container-check.mcap" --quiet > "$LOG" 2>&1 &
COORD=$!
in_image worker --connect "tcp/127.0.0.1:$PORT" --procs 1 --exit-after-run --quiet &
WORKER=$!
wait $COORD
wait $WORKER || true
cat "$LOG"
grep -q "by 1 workers" "$LOG" && echo "container check: a worker in the image served the run"
