"""A multi-host deployment in Linux network namespaces, through the real CLI (issue 12): two sites,
each a LAN with its router (`farm router`), meshed; a coordinator host, a worker on each site that
connects only to its site's router, and a recorder host that finds the farm by multicast scouting
alone and writes the record there."""

from __future__ import annotations

import json
import os
import sys
from collections import Counter
from pathlib import Path

import pytest

from app.local_processes import stop_processes
from record.reader import scan
from tests import netns

ROOT = Path(__file__).resolve().parents[1]
why_not = netns.available()
pytestmark = pytest.mark.skipif(why_not is not None, reason=f"network namespaces: {why_not}")


def _farm(*args: str) -> list[str]:
    return [sys.executable, "-m", "app", *args]


def test_two_sites_meshed_by_routers_run_one_farm_recorded_on_the_recorder_host(tmp_path):
    cfg = tmp_path / "run.toml"
    # the smoke config's 1,000 tournaments: with 300 a fast day's run was over within a second
    cfg.write_text((ROOT / "configs/smoke.toml").read_text())
    net = netns.Network(f"lf{os.getpid() % 100000}")
    procs = []
    logs: dict[str, Path] = {}

    def start(ns: str, name: str, *args: str):
        logs[name] = tmp_path / f"{name}.log"
        p = net.spawn(ns, _farm(*args), logs[name])
        procs.append(p)
        return p

    def all_logs() -> str:
        return "\n".join(f"--- {n}\n{p.read_text()}" for n, p in logs.items() if p.exists())

    try:
        net.lan("a")
        net.lan("b")
        router1 = net.host("router1", ("a", "10.77.1.1/24"))
        router2 = net.host("router2", ("b", "10.77.2.1/24"), ("a", "10.77.1.9/24"))
        coord = net.host("coord", ("a", "10.77.1.2/24"))
        worker1 = net.host("worker1", ("a", "10.77.1.3/24"))
        worker2 = net.host("worker2", ("b", "10.77.2.3/24"))
        rec = net.host("recorder", ("a", "10.77.1.5/24"))
        start(router1, "router1", "router", "--listen", "tcp/10.77.1.1:7447")
        start(
            router2, "router2", "router", "--listen", "tcp/10.77.2.1:7447", "--connect", "tcp/10.77.1.1:7447"
        )
        record = tmp_path / "recorder-host" / "run.mcap"
        recorder = start(rec, "recorder", "recorder", "-o", str(record), "--wait", "120")  # scouting only
        # the workers wait for the run, so that both sites serve it from its start: a worker that came
        # after the coordinator could find the run over (site a's worker alone once did all of it)
        for ns, name, router in ((worker1, "worker1", "10.77.1.1"), (worker2, "worker2", "10.77.2.1")):
            start(ns, name, "worker", "--connect", f"tcp/{router}:7447", "--procs", "1", "--exit-after-run")
        coordinator = start(
            coord, "coordinator", "coordinator", "-c", str(cfg), "--connect", "tcp/10.77.1.1:7447",
            "--recorder", "remote", "-q",
        )  # fmt: skip
        assert coordinator.wait(timeout=240) == 0, all_logs()
        assert recorder.wait(timeout=60) == 0, all_logs()
    finally:
        stop_processes(procs)
        net.close()
    s = scan(record)
    assert s.complete
    topics = {cid: ch.topic for cid, ch in s.channels.items()}
    evaluations = [json.loads(m.data) for m in s.messages if topics[m.channel_id] == "/evaluation"]
    by_worker = Counter(e["worker"] for e in evaluations if not e["cached"])
    assert len(by_worker) == 2 and min(by_worker.values()) > 20, by_worker  # both sites served
    assert max(Counter(e["eval_id"] for e in evaluations).values()) == 1
    meta = {m.name: dict(m.metadata) for m in s.metadata}
    assert meta["recording"]["ended"] == "true" and meta["recording"]["trajectories_missing"] == "0"
    assert int(meta["summary"]["evaluations"]) == sum(by_worker.values())
