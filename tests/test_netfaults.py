"""Network faults, for real (``make soak``): the coordinator and a worker host in separate Linux network
namespaces joined by a veth pair; the link is cut, delayed and made lossy with ``ip`` and ``tc netem``.
Each run must complete with every loss counted, every evaluation recorded once, and the workers coming
back by themselves. Needs root and iproute2; skipped with the reason otherwise."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from farmkit import ROOT, wait_until

from record.reader import iter_messages, metadata, scan

pytestmark = pytest.mark.soak

COORD_IP, WORKER_IP = "10.77.0.1", "10.77.0.2"
PORT = 7447


def _no_netns() -> str | None:
    if os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None or shutil.which("tc") is None:
        return "iproute2 (ip, tc) is not installed"
    probe = subprocess.run(["ip", "netns", "add", f"lf-probe-{os.getpid()}"], capture_output=True, text=True)
    if probe.returncode != 0:
        return f"ip netns does not work here: {probe.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", f"lf-probe-{os.getpid()}"], check=False)
    return None


SKIP = _no_netns()


def sh(*cmd: str) -> None:
    subprocess.run(cmd, check=True, capture_output=True, text=True)


class TwoHosts:
    """A coordinator host and a worker host: namespaces ``lfc-PID`` and ``lfw-PID``, veth between."""

    def __init__(self) -> None:
        tag = os.getpid()
        self.coord, self.worker = f"lfc-{tag}", f"lfw-{tag}"
        self.c_if, self.w_if = f"vc{tag % 100000}", f"vw{tag % 100000}"
        for ns in (self.coord, self.worker):
            sh("ip", "netns", "add", ns)
            sh("ip", "-n", ns, "link", "set", "lo", "up")
        sh(
            "ip",
            "link",
            "add",
            self.c_if,
            "netns",
            self.coord,
            "type",
            "veth",
            "peer",
            self.w_if,
            "netns",
            self.worker,
        )
        sh("ip", "-n", self.coord, "addr", "add", f"{COORD_IP}/24", "dev", self.c_if)
        sh("ip", "-n", self.worker, "addr", "add", f"{WORKER_IP}/24", "dev", self.w_if)
        self.link(True)

    def link(self, up: bool) -> None:
        state = "up" if up else "down"
        sh("ip", "-n", self.coord, "link", "set", self.c_if, state)
        sh("ip", "-n", self.worker, "link", "set", self.w_if, state)

    def qdisc(self, *spec: str) -> None:
        """Impair both directions (each side's egress) with a tc qdisc; skip if the kernel lacks it."""
        for ns, dev in ((self.coord, self.c_if), (self.worker, self.w_if)):
            cmd = ["ip", "netns", "exec", ns, "tc", "qdisc", "replace", "dev", dev, "root", *spec]
            done = subprocess.run(cmd, capture_output=True, text=True)
            if done.returncode != 0:
                pytest.skip(f"this kernel has no tc qdisc {spec[0]!r} ({done.stderr.strip()})")

    def run(self, ns: str, args: list[str], log: Path) -> subprocess.Popen[bytes]:
        with log.open("w") as out:
            return subprocess.Popen(
                ["ip", "netns", "exec", ns, sys.executable, "-m", "app", *args],
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                cwd=ROOT,
                start_new_session=True,
            )

    def close(self) -> None:
        for ns in (self.coord, self.worker):
            subprocess.run(["ip", "netns", "del", ns], check=False, capture_output=True)


@pytest.fixture
def hosts():
    if SKIP:
        pytest.skip(SKIP)
    h = TwoHosts()
    yield h
    h.close()


def _config(tmp_path: Path, tournaments: int) -> Path:
    text = (ROOT / "configs" / "smoke.toml").read_text()
    path = tmp_path / "run.toml"
    text = text.replace("max_tournaments = 1000", f"max_tournaments = {tournaments}")
    # evaluation records only: a trajectory is 23 KB, which a 1 Mbit/s link carries 5 times a second
    path.write_text(text + "\n[record]\ntrajectories = false\n")
    return path


def _evaluations(path: Path) -> list[dict]:
    return [json.loads(d) for _, _, d in iter_messages(path, ["/evaluation"])]


def _recorded(path: Path) -> int:
    if not path.exists():
        return 0
    s = scan(path)
    topics = {cid: ch.topic for cid, ch in s.channels.items()}
    return sum(topics.get(m.channel_id) == "/evaluation" for m in s.messages)


def _farm_run(hosts: TwoHosts, tmp_path: Path, tournaments: int, fault) -> tuple[dict, list[dict], float]:
    """Coordinator and a 2-process worker host; ``fault()`` runs once 150 evaluations are recorded.
    Returns the summary, the evaluation records and the time the fault ended."""
    record = tmp_path / "run.mcap"
    coord = hosts.run(
        hosts.coord,
        ["coordinator", "-q", "-c", str(_config(tmp_path, tournaments)), "--listen", f"tcp/{COORD_IP}:{PORT}",
         "-o", str(record)],
        tmp_path / "coordinator.log",
    )  # fmt: skip
    worker = hosts.run(
        hosts.worker,
        ["worker", "-q", "--connect", f"tcp/{COORD_IP}:{PORT}", "--procs", "2", "--lease-ms", "3000"],
        tmp_path / "worker.log",
    )
    try:
        wait_until(lambda: _recorded(record) >= 150, timeout=120, what="150 recorded evaluations")
        fault()
        restored = time.time()
        assert coord.wait(timeout=300) == 0, (tmp_path / "coordinator.log").read_text()[-3000:]
    finally:
        for p in (worker, coord):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
                try:
                    p.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait()
    summary = metadata(record)["summary"]
    records = _evaluations(record)
    ids = [r["eval_id"] for r in records]
    assert len(ids) == len(set(ids)), "an evaluation was recorded twice"
    assert int(summary["tournaments"]) == tournaments
    assert sum(not r["cached"] for r in records) == int(summary["evaluations"])
    return summary, records, restored


def test_a_worker_host_cut_off_longer_than_its_lease_rejoins_by_itself(hosts, tmp_path):
    def cut():
        hosts.link(False)
        time.sleep(6)  # twice the 3 s lease: the coordinator sees the workers leave
        hosts.link(True)

    summary, records, restored = _farm_run(hosts, tmp_path, 2500, cut)
    assert int(summary["redispatched"]) >= 1  # what they held was sent again: counted, not lost
    assert any(r["received_at"] > restored for r in records)  # they came back without a restart


def test_netem_is_there_for_the_lossy_link_test(hosts):
    """Checked first, so that a missing sch_netem skips the lossy-link test at once, not after a run."""
    hosts.qdisc("netem", "delay", "100ms", "loss", "5%")


def test_a_slow_lossy_link_100ms_and_5_percent_loss_still_completes(hosts, tmp_path):
    hosts.qdisc("netem", "delay", "100ms", "loss", "5%")  # skips here where the kernel has no netem
    hosts.qdisc("pfifo_fast")
    _, records, _ = _farm_run(
        hosts, tmp_path, 1500, lambda: hosts.qdisc("netem", "delay", "100ms", "loss", "5%")
    )
    assert len({r["worker"] for r in records if not r["cached"]}) == 2


def test_a_congested_link_of_1_mbit_s_still_completes(hosts, tmp_path):
    """Where netem is missing, tbf still makes a slow link: 1 Mbit/s, up to 200 ms of queueing."""
    hosts.qdisc("tbf", "rate", "1mbit", "burst", "16kbit", "latency", "200ms")
    hosts.qdisc("pfifo_fast")
    _, records, restored = _farm_run(
        hosts,
        tmp_path,
        1500,
        lambda: hosts.qdisc("tbf", "rate", "1mbit", "burst", "16kbit", "latency", "200ms"),
    )
    assert len({r["worker"] for r in records if r["received_at"] > restored and not r["cached"]}) == 2


def test_a_20_second_partition_of_the_coordinator_from_all_workers(hosts, tmp_path):
    def partition():
        hosts.link(False)
        time.sleep(20)
        hosts.link(True)

    summary, records, restored = _farm_run(hosts, tmp_path, 2500, partition)
    assert int(summary["redispatched"]) >= 1
    after = {r["worker"] for r in records if r["received_at"] > restored and not r["cached"]}
    assert len(after) == 2  # both worker processes rejoined by themselves
