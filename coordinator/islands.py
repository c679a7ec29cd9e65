"""An island's migration (docs/algorithm.md, "Islands"): every ``migration_interval`` tournaments it
sends its best genomes to the islands after it (a ring) or to all the others; what arrives from those
before it takes the places of offspring and is evaluated here like any other.

Migrants are sealed with the islands' key (farm/auth.py, ``island_key``: only holders of the run key
make it), numbered, and taken from each source at most as often as the migration interval lets it
send: a stranger's, a replay and a flood are dropped and counted."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import zenoh

from coordinator.optimizer import AskTell
from coordinator.stats import CoordinatorStats
from farm.auth import AuthError, Session, island_key
from farm.bus import Keys, island_base, island_run_id
from farm.config import FarmConfig
from farm.ratelimit import RateLimitedLog
from farm.wire import MAX_REPLY_BYTES, WireError, decode_migrants, encode_migrants

log = logging.getLogger("farm.coordinator")


class Migration:
    def __init__(
        self,
        cfg: FarmConfig,
        session: zenoh.Session,
        keys: Keys,
        run_id: str,
        island: int | None,
        engine: AskTell,
        stats: CoordinatorStats,
        emit: Callable[[str, object], None],
        bad: RateLimitedLog,
        run_key: bytes,
    ) -> None:
        self.cfg = cfg
        self.session = session
        self.keys = keys
        self.run_id = run_id
        self.island = island  # its index in a run of several islands; None: a run of one population
        self.engine = engine
        self.stats = stats
        self._emit = emit
        self.bad = bad
        self._next = cfg.islands.migration_interval  # the tournament of the next emigration
        key = island_key(run_key, island_base(run_id))
        own = island_run_id(island_base(run_id), island) if island is not None else run_id
        self._out = Session(key, own, "island")  # sealed under the island's own id, kept by a resumed one
        self._in = {source: Session(key, source, "island") for source in self.sources()}
        self._taken_at: dict[str, int] = {}  # source -> this island's tournaments when it last gave

    def sources(self) -> list[str]:
        """The islands whose emigrants come here: the one before in the ring, or every other."""
        n = self.cfg.islands.count
        if self.island is None or n < 2:
            return []
        base = island_base(self.run_id)
        if self.cfg.islands.topology == "ring":
            return [island_run_id(base, (self.island - 1) % n)]
        return [island_run_id(base, i) for i in range(n) if i != self.island]

    def arrive(self, sample: zenoh.Sample, taking: bool) -> None:
        """Migrants from another island; ``taking`` false once the run is ending (they are dropped)."""
        isl = self.cfg.islands
        source = self.keys.run_of(str(sample.key_expr))
        session = self._in.get(source or "")
        try:
            if session is None:
                raise AuthError(f"migrants from {source!r}, which sends none here")
            _, body = session.open("migrants", sample.payload.to_bytes(), max_body=MAX_REPLY_BYTES)
            run, genomes, refused = decode_migrants(body, self.cfg.task.bounds, isl.migrants)
        except (AuthError, WireError) as exc:
            self.stats.bad_messages += 1
            self.bad.warning("bad-migrants", "dropped a migrants message: %s", exc)
            return
        tournaments = self.engine.stats.tournaments
        last = self._taken_at.get(session.member)
        if last is not None and tournaments - last < isl.migration_interval // 2:
            self.stats.migrants_dropped += len(genomes)  # faster than an island sends: a flood
            self.bad.warning(
                "migrant-flood", "dropped %d migrants from %s: too soon after the last", len(genomes), run
            )
            return
        self._taken_at[session.member] = tournaments
        kind = self.cfg.run.genome
        for g in [g for g in genomes if g.kind is not kind]:  # a variation operator would fail on it
            refused.append(f"a {g.kind.value} genome, this run evolves {kind.value} genomes")
        genomes = [g for g in genomes if g.kind is kind]
        for reason in refused:
            self.stats.bad_messages += 1
            self.bad.warning("bad-migrants", "dropped a migrant from %s: %s", run, reason)
        if genomes and taking:
            self.engine.immigrate(genomes)  # type: ignore[attr-defined]
            self.stats.migrants_in += len(genomes)
            log.debug("took %d migrants from %s", len(genomes), run)
            self._emit("migrants", (run, len(genomes), False))

    def emigrate(self) -> None:
        """Send the best genomes once the engine has run ``migration_interval`` more tournaments."""
        isl = self.cfg.islands
        tournaments = self.engine.stats.tournaments
        if self.island is None or isl.count < 2 or tournaments < self._next:
            return
        self._next = tournaments + isl.migration_interval
        genomes = self.engine.best_genomes(isl.migrants)  # type: ignore[attr-defined]
        if not genomes:
            return
        try:
            # under the island's own id, which a resumed segment (RUN-iI-r1) keeps
            own = island_run_id(island_base(self.run_id), self.island)
            # numbered from the clock, so that a resumed segment's come after its crashed one's
            self._out.sent = max(self._out.sent, time.time_ns() // 1000)
            sealed = self._out.seal("migrants", encode_migrants(self.run_id, genomes))
            self.session.put(self.keys.migrants(own), sealed)
        except zenoh.ZError as exc:
            log.warning("could not send %d migrants: %s", len(genomes), exc)
            return
        self.stats.migrants_out += len(genomes)
        log.debug("sent %d migrants at tournament %d", len(genomes), tournaments)
        self._emit("migrants", (self.run_id, len(genomes), True))
