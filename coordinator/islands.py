"""An island's migration (docs/algorithm.md, "Islands"): every ``migration_interval`` tournaments it
sends its best genomes to the islands after it (a ring) or to all the others; what arrives from those
before it takes the places of offspring and is evaluated here like any other."""

from __future__ import annotations

import logging
from collections.abc import Callable

import zenoh

from coordinator.optimizer import AskTell
from coordinator.stats import CoordinatorStats
from farm.bus import Keys, island_base, island_run_id
from farm.config import FarmConfig
from farm.ratelimit import RateLimitedLog
from farm.wire import WireError, decode_migrants, encode_migrants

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
        try:
            run, genomes, refused = decode_migrants(
                sample.payload.to_bytes(), self.cfg.task.bounds, isl.migrants
            )
        except WireError as exc:
            self.stats.bad_messages += 1
            self.bad.warning("bad-migrants", "dropped a migrants message: %s", exc)
            return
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
            self.session.put(self.keys.migrants(own), encode_migrants(self.run_id, genomes))
        except zenoh.ZError as exc:
            log.warning("could not send %d migrants: %s", len(genomes), exc)
            return
        self.stats.migrants_out += len(genomes)
        log.debug("sent %d migrants at tournament %d", len(genomes), tournaments)
        self._emit("migrants", (self.run_id, len(genomes), True))
