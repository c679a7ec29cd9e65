"""``farm rerun RUN.mcap [--simulate]``: drive a fresh engine through a recorded run, call by call.

A farm run is not reproducible from its seed: results arrive in the workers' timing order, and the
engine's random draws follow that order. The record keeps the order (``/engine/order``: every ask
with the requests it handed out, every tell and every abandon) and every result's error profile
(``/evaluation``), so the run can be driven again in process: the engine, seeded as the run was, is
asked and told exactly as the coordinator did. With the recorded results it must hand out the same
requests at every ask and end in the same state (the summary's ``digest``: population, scores, best
and random state) with the same best; with ``--simulate`` every told result is simulated again and
must equal the recorded one bit for bit. Any difference is reported with the call where it appeared.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from farm.config import ConfigError, FarmConfig, config_of
from farm.termination import Cut, ErrorProfile
from record.reader import full_run, iter_messages, message_json, metadata
from record.schemas import ORDER_ABANDON, ORDER_ASK, ORDER_HANDED_OUT, ORDER_RETRACT, ORDER_TELL


class RerunError(ValueError):
    """The record cannot be driven again, or the run it drives differs; the message says where."""


@dataclass(frozen=True)
class RerunReport:
    calls: int
    tells: int
    simulated: int
    best_fitness: float
    recorded_best: float
    digest: str
    recorded_digest: str | None

    @property
    def same(self) -> bool:
        return self.digest == self.recorded_digest and self.best_fitness == self.recorded_best


def _profile(record: dict[str, Any], cfg: FarmConfig) -> ErrorProfile:
    complete = full_run(record)
    checked = cfg.task.channel.enabled and not complete
    return ErrorProfile(
        n_steps=cfg.task.sim.n_steps,
        steps=int(record["steps"]),
        error=float(record["error"]),
        cut=Cut(record["cut"]),
        width=float(record["channel_width"]) if checked else math.inf,
        bound=float(record.get("bound", math.inf)),
        record_steps=tuple(record["records_k"]),
        record_d2=tuple(float(x) for x in record["records_d2"]),
        record_error=tuple(float(x) for x in record["records_e"]),
    )


def rerun(path: str | Path, simulate: bool = False) -> RerunReport:
    from coordinator.optimizer import make_optimizer

    meta = metadata(path)
    version = meta.get("run", {}).get("legfarm_format", "0")
    if not version.isdigit() or int(version) < 3:
        raise RerunError("the record was written before runs kept their order (format 3); it cannot be rerun")
    try:
        cfg = config_of(meta)
    except ConfigError as exc:
        raise RerunError(str(exc)) from None
    if cfg.islands.count > 1:
        raise RerunError(
            "an island of a run of several takes genomes from the others, which its record does not keep "
            "as engine calls; farm rerun covers runs of one island"
        )
    order: list[tuple[int, int]] = []
    records: dict[int, dict[str, Any]] = {}
    for topic, _, data in iter_messages(path, ["/engine/order", "/evaluation"]):
        msg = message_json(data)
        if topic == "/engine/order":
            if msg["first"] != len(order):
                raise RerunError(
                    f"the order log has a gap: calls {len(order)} to {msg['first'] - 1} are missing"
                )
            order += zip(msg["op"], msg["value"], strict=True)
        elif not msg["cached"]:
            records[int(msg["eval_id"])] = msg
    engine = make_optimizer(cfg)
    tells = simulated = 0
    i = 0
    while i < len(order):
        op, value = order[i]
        if op == ORDER_ASK:
            want = []
            i += 1
            while i < len(order) and order[i][0] == ORDER_HANDED_OUT:
                want.append(order[i][1])
                i += 1
            got = [r.eval_id for r in engine.ask(value)]
            if got != want:
                raise RerunError(f"call {i}: ask({value}) handed out {got}; the run handed out {want}")
            continue
        if op == ORDER_TELL:
            record = records.get(value)
            if record is None:
                raise RerunError(f"call {i}: evaluation {value} was told, but its record is missing")
            _same_request(engine.request(value), record, cfg, i)
            profile = _profile(record, cfg)
            if simulate:
                profile = _simulate(engine, value, cfg, profile, i)
                simulated += 1
            told = engine.tell(value, profile)
            if told.value != "accepted":
                raise RerunError(f"call {i}: telling evaluation {value} was {told.value}")
            tells += 1
        elif op == ORDER_ABANDON:
            if not engine.abandon(value):
                raise RerunError(f"call {i}: evaluation {value} was given up, but it was not out")
        elif op == ORDER_RETRACT:
            engine.retract(value)
        else:
            raise RerunError(f"call {i}: unknown operation {op}")
        i += 1
    summary = meta.get("summary", {})
    return RerunReport(
        calls=len(order),
        tells=tells,
        simulated=simulated,
        best_fitness=engine.stats.best_fitness,
        recorded_best=float(summary.get("best_fitness", "inf")),
        digest=engine.digest(),
        recorded_digest=summary.get("digest"),
    )


def _same_request(req: Any, record: dict[str, Any], cfg: FarmConfig, call: int) -> None:
    """The engine must be asking what the run asked: the same genome, channel, bound and kind."""
    from farm.codec import genome_from_json

    if req is None:
        raise RerunError(f"call {call}: evaluation {record['eval_id']} is told but was never asked")
    want = (
        genome_from_json(record["genome"]),
        float(record["channel_width"]),
        float(record.get("bound", math.inf)),
    )
    got = (req.genome, req.channel_width, req.bound)
    if got != want or full_run(record) != req.complete:
        raise RerunError(
            f"call {call}: evaluation {record['eval_id']} asks for another run than the record holds "
            f"(genome, channel width, bound or completeness differ)"
        )


def _simulate(engine: Any, eval_id: int, cfg: FarmConfig, recorded: ErrorProfile, call: int) -> ErrorProfile:
    from sim import evaluate

    req = engine.request(eval_id)
    if req is None:
        raise RerunError(f"call {call}: evaluation {eval_id} is told but was never asked")
    task = cfg.task.with_channel_width(req.channel_width)
    r = evaluate(task, req.genome, record=False, check=not req.complete, bound=req.bound)
    if r.profile is None or r.profile != recorded:
        raise RerunError(
            f"call {call}: evaluation {eval_id} simulated again gives {r.fitness!r} over {r.steps} steps; "
            f"the record has error {recorded.error!r} over {recorded.steps} steps"
        )
    return r.profile
