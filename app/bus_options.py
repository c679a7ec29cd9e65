"""What a run through the farm is given besides its configuration, and the router session it opens.

`farm coordinator` runs one coordinator (app/run_bus.py) or, with ``[islands] count`` above one, the
processes of several islands (app/run_islands.py); both are given a :class:`BusRunOptions`.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import zenoh

from farm.auth import (
    OPEN_KEY,
    RUN_KEY_ENV,
    AuthError,
    default_run_key_path,
    read_run_key,
    run_key_from_environment,
    write_run_key,
)
from farm.bus import session_config

# a free port on loopback: processes started on this host find it in the session's endpoints
LOOPBACK_ANY_PORT = "tcp/127.0.0.1:0"


class RecorderMode(StrEnum):
    """Who writes the run's MCAP (docs/recording.md, "The recorder role")."""

    LOCAL = "local"  # a `farm recorder` process on this host, started and watched by the coordinator
    REMOTE = "remote"  # a `farm recorder` elsewhere on the bus; work waits until one comes
    INLINE = "inline"  # this process, as before the recorder role (trajectories pass through it)


@dataclass(frozen=True)
class BusRunOptions:
    """How a run meets the bus, which processes it starts on this host, what it prints and where
    its record goes (``output`` None: the configuration's choice)."""

    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    zenoh_config: Path | None = None  # a full Zenoh config file; with it, nothing is listened on by default
    local_workers: int = 0  # worker processes this run starts on this host
    quiet: bool = False
    echo: Callable[[str], None] = print
    output: Path | None = None
    overwrite: bool = False
    secure: Path | None = None  # a `farm secure init` directory: its processes are started with it
    recorder_mode: RecorderMode = RecorderMode.LOCAL
    run_key: bytes | None = None  # None: the environment's (LEGFARM_RUN_KEY), as local processes get it
    handover_seconds: float | None = None  # how long the end waits for the recorder (None: 120 s, 60 local)
    trusted_workers: tuple[str, ...] = ()  # an island's: the ids of its run's local workers (unchecked)


def router_session(opts: BusRunOptions, local_processes: bool) -> zenoh.Session:
    """The run's router session. Given no endpoints and no Zenoh config, it listens on a free port
    on loopback when ``local_processes`` (processes of this host must reach it), else where Zenoh's
    defaults say."""
    listen = list(opts.listen)
    if local_processes and not listen and opts.zenoh_config is None:
        listen = [LOOPBACK_ANY_PORT]
    return zenoh.open(session_config("router", listen, opts.connect, opts.zenoh_config))


class RecordIncomplete(RuntimeError):
    """The run ended, but part of its record reached no file: `farm coordinator` exits non-zero."""


OPEN_BUS_WARNING = (
    "warning: --open: this run's key is the open one, which everyone has. Anyone who reaches the bus "
    "can join as a worker (its results are checked by sampling only; two ids of its own can verify "
    "each other's fakes), record the run, read every genome, and send migrants. Messages are still "
    "sealed per session: nobody can speak under another member's id or change its messages."
)


def resolve_run_key(
    given: Path | None, open_bus: bool, secure: Path | None, make: bool, echo: Callable[[str], None]
) -> bytes:
    """The run key a command uses (docs/protocol.md, "Authentication"), the first of: ``--open``'s,
    the file ``given``, ``LEGFARM_RUN_KEY`` (how a coordinator hands its key to the processes it
    starts), the secure directory's ``run.key``, ``LEGFARM_RUN_KEY_FILE`` or the default file. With
    ``make`` (a coordinator) a file that does not exist yet is made. The key is put in the
    environment, so that the processes this one starts have it. AuthError if there is none."""
    if open_bus and given is not None:
        raise AuthError("--open and --run-key exclude each other")
    if open_bus:
        echo(OPEN_BUS_WARNING)
        key = OPEN_KEY
    elif given is not None:
        key = _key_file(given, make, echo)
    elif os.environ.get(RUN_KEY_ENV):
        found = run_key_from_environment()
        assert found is not None
        key = found[0]
    elif secure is not None:
        key = _key_file(secure / "run.key", make, echo)
    else:
        found = run_key_from_environment()
        if found is not None:
            key = found[0]
        elif make:
            key = _key_file(default_run_key_path(), make, echo)
        else:
            raise AuthError(
                f"no run key: give --run-key FILE (a copy of the coordinator's, by default "
                f"{default_run_key_path()}), set {RUN_KEY_ENV}, or --open to serve open runs"
            )
    os.environ[RUN_KEY_ENV] = key.hex()
    return key


def _key_file(path: Path, make: bool, echo: Callable[[str], None]) -> bytes:
    if path.exists():
        return read_run_key(path)
    if not make:
        raise AuthError(f"run key {path} does not exist (copy the coordinator's there, or give --open)")
    key = write_run_key(path)
    echo(f"made a run key in {path}: workers and recorders on other hosts need a copy (--run-key)")
    return key
