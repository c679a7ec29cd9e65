"""What a run through the farm is given besides its configuration, and the router session it opens.

`farm coordinator` runs one coordinator (app/run_bus.py) or, with ``[islands] count`` above one, the
processes of several islands (app/run_islands.py); both are given a :class:`BusRunOptions`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import zenoh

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


def router_session(opts: BusRunOptions, local_processes: bool) -> zenoh.Session:
    """The run's router session. Given no endpoints and no Zenoh config, it listens on a free port
    on loopback when ``local_processes`` (processes of this host must reach it), else where Zenoh's
    defaults say."""
    listen = list(opts.listen)
    if local_processes and not listen and opts.zenoh_config is None:
        listen = [LOOPBACK_ANY_PORT]
    return zenoh.open(session_config("router", listen, opts.connect, opts.zenoh_config))
