"""The bundled simulator in the test's own process, joined to a GroundStation in memory.

The fast lane: no sockets, no second process, no wall clock. The simulator's server ticks
on the event loop's clock (run it on :class:`virtualtime.VirtualTimeLoop` and a whole
mission takes seconds of CPU, deterministically); the ground station talks to it through
a :class:`swarmgcs.link.transports.MemoryConnection`. Each vehicle is one address on that
connection, as vehicles behind one telemetry radio are. Bytes still cross as MAVLink
frames, encoded and decoded by each side's own code, so what is tested is the wire.

Tests may import sitl; swarmgcs never does (tests/test_imports.py).
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass

import numpy as np

from sitl.cli import apply_param_defaults, default_spread, layout_positions, system_ids
from sitl.geodesy import LocalTangentPlane
from sitl.params import load_airframe
from sitl.server import Link, LinkStats, Server, _handle, _parser, parse_datagram
from sitl.vehicle import Fleet
from sitl.world import World
from swarmgcs.link.gcs import GroundStation
from swarmgcs.link.transports import MemoryConnection

TICK_S = 0.01
"""s: the simulator's tick, as `python -m sitl` runs it."""


class MemoryLink(Link):
    """The simulator's side of the memory connection: vehicle i is address i."""

    kind = "memory"

    def __init__(self, fleet: Fleet) -> None:
        self.fleet = fleet
        self.stats = LinkStats()
        self.parsers = [_parser() for _ in range(fleet.n)]
        self.gcs: MemoryConnection | None = None
        self._flush_pending = False
        self.silenced: set[int] = set()
        """Rows whose link is down both ways (a radio out of range): nothing in, nothing out."""

    def filenos(self) -> list[int]:
        return []

    def describe(self, i: int) -> str:
        return f"memory {i}"

    def receive(self, data: bytes, i: int) -> None:
        """Frames the ground station wrote to vehicle ``i`` (handled at once, as the real
        server handles a datagram when it arrives); the replies go out right after."""
        if i in self.silenced:
            return
        self.stats.datagrams_in += 1
        self.stats.bytes_in += len(data)
        msgs, bad = parse_datagram(self.parsers[i], data)
        if bad:
            self.fleet.counters["rx_bad"][i] += bad
        for m in msgs:
            _handle(self.fleet, i, m)
        if self.fleet.dirty and not self._flush_pending:
            self._flush_pending = True
            asyncio.get_running_loop().call_soon(self.flush)

    def flush(self) -> None:
        self._flush_pending = False
        fleet, gcs = self.fleet, self.gcs
        for i in fleet.dirty:
            box = fleet.outbox[i].frames
            if gcs is not None and i not in self.silenced:
                data = b"".join(box)
                self.stats.datagrams_out += 1
                self.stats.bytes_out += len(data)
                gcs.deliver(data, i)
            box.clear()
        fleet.dirty.clear()

    def close(self) -> None:
        self.gcs = None


@dataclass
class InProcessSitl:
    """N simulated vehicles stepped every TICK_S on the running loop's clock."""

    world: World
    fleet: Fleet
    server: Server
    link: MemoryLink

    @classmethod
    def build(
        cls,
        count: int,
        *,
        home: tuple[float, float, float],
        layout: str = "random",
        spread: float | None = None,
        min_separation: float = 3.0,
        seed: int = 0,
        airframe: str = "f450",
        params: dict[str, float] | None = None,
    ) -> InProcessSitl:
        """As `python -m sitl --count ... --layout ... --seed ...` builds its world."""
        frame = load_airframe(airframe)
        rng = np.random.default_rng(seed)
        side = spread or default_spread(count, min_separation)
        xy = layout_positions(count, layout, side, min_separation, rng)
        positions = np.column_stack([xy, np.zeros(count)])
        north = np.full(count, np.pi / 2.0)
        world = World(frame, positions, north, rng=rng)
        fleet = Fleet(world, LocalTangentPlane(*home), system_ids(count), unix_epoch_s=time.time())
        apply_param_defaults(fleet, params or {})
        link = MemoryLink(fleet)
        server = Server(fleet, link, tick_s=TICK_S)
        return cls(world, fleet, server, link)

    @classmethod
    def for_mission(cls, m) -> InProcessSitl:
        s = m.sitl
        return cls.build(
            s.count, home=s.home, layout=s.layout, spread=s.spread,
            min_separation=s.min_separation, seed=s.seed, airframe=s.airframe,
            params=s.params,
        )

    async def run(self) -> None:
        """Tick on absolute deadlines of the loop's clock, forever (cancel to stop)."""
        loop = asyncio.get_running_loop()
        deadline = loop.time()
        while True:
            self.server.tick()
            deadline += TICK_S
            await asyncio.sleep(max(0.0, deadline - loop.time()))

    def connection(self, gcs: GroundStation) -> MemoryConnection:
        """The ground station's end (give it to ``gcs.attach``)."""
        conn = MemoryConnection("sitl", gcs.codec_of(0), gcs.sink, self.link.receive)
        self.link.gcs = conn
        return conn


@contextlib.asynccontextmanager
async def flying(sim: InProcessSitl, gcs: GroundStation) -> AsyncIterator[InProcessSitl]:
    """Run ``sim`` and join it to the (entered) ground station for the block's duration."""
    task = asyncio.ensure_future(sim.run())
    await gcs.attach(sim.connection(gcs))
    try:
        yield sim
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


def airborne_min_distance(p: np.ndarray, above_m: float = 1.0) -> float:
    """m: the closest two of the vehicles at ``p`` (N, 3, ENU, the simulator's truth) that
    are higher than ``above_m`` (inf with fewer than two up)."""
    up = np.flatnonzero(p[:, 2] > above_m)
    if up.size < 2:
        return float("inf")
    d = np.linalg.norm(p[up, None] - p[None, up], axis=2)
    d[np.diag_indices_from(d)] = np.inf
    return float(d.min())
