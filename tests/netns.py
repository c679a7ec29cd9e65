"""Hosts and LANs made of Linux network namespaces (root only): each host a namespace with one veth
per LAN it is on, each LAN a bridge in a namespace of its own. Traffic stays inside them."""

from __future__ import annotations

import os
import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path


def available() -> str | None:
    """Why namespaces cannot be used here, or None."""
    if os.geteuid() != 0:
        return "needs root (ip netns)"
    if shutil.which("ip") is None:
        return "needs iproute2 (ip)"
    probe = f"lfprobe{os.getpid()}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if made.returncode != 0:
        return f"ip netns add failed: {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def _ip(*args: str, ns: str | None = None) -> None:
    cmd = ["ip", *args] if ns is None else ["ip", "netns", "exec", ns, "ip", *args]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: {done.stderr.strip()}")


@dataclass
class Network:
    """Namespaces named ``{tag}-...``; :meth:`close` removes every one it made."""

    tag: str
    namespaces: list[str] = field(default_factory=list)
    _lans: dict[str, str] = field(default_factory=dict)  # LAN name -> its switch namespace
    _links: int = 0

    def _ns(self, name: str) -> str:
        ns = f"{self.tag}-{name}"
        _ip("netns", "add", ns)
        self.namespaces.append(ns)
        _ip("link", "set", "lo", "up", ns=ns)
        return ns

    def lan(self, name: str) -> None:
        sw = self._ns(f"sw{name}")
        _ip("link", "add", "br0", "type", "bridge", ns=sw)
        _ip("link", "set", "br0", "up", ns=sw)
        self._lans[name] = sw

    def host(self, name: str, *addresses: tuple[str, str]) -> str:
        """A host with an address on each ``(lan, "10.x.y.z/24")``; multicast goes out the first."""
        ns = self._ns(name)
        for i, (lan, address) in enumerate(addresses):
            self._links += 1
            a, b = f"{self.tag[:6]}{self._links}a", f"{self.tag[:6]}{self._links}b"
            _ip("link", "add", a, "type", "veth", "peer", "name", b)
            _ip("link", "set", a, "netns", ns)
            _ip("link", "set", b, "netns", self._lans[lan])
            _ip("link", "set", b, "master", "br0", "up", ns=self._lans[lan])
            _ip("link", "set", a, "name", f"eth{i}", ns=ns)
            _ip("addr", "add", address, "dev", f"eth{i}", ns=ns)
            _ip("link", "set", f"eth{i}", "up", ns=ns)
            if i == 0:  # Zenoh's scouting multicasts 224.0.0.224: it needs a route
                _ip("route", "add", "224.0.0.0/4", "dev", "eth0", ns=ns)
        return ns

    def spawn(self, ns: str, cmd: list[str], log: Path) -> subprocess.Popen[bytes]:
        with log.open("w") as out:
            return subprocess.Popen(
                ["ip", "netns", "exec", ns, *cmd],
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
            )

    def close(self) -> None:
        for ns in reversed(self.namespaces):
            subprocess.run(["ip", "netns", "pids", ns], capture_output=True)
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        self.namespaces.clear()
