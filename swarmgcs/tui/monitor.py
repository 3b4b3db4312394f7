"""``swarmgcs tui --connect URLS``: watch vehicles in the TUI without flying a mission.

The screens are the same as ``swarmgcs fly --tui``. With no runner there is nothing to
pause, resume or skip, so the commands are the safe ones only: land or RTL all or the
selected vehicles, and disarm vehicles that are on the ground (never forced).
:class:`LinkCommands` carries them out with the ground station's fleet operations, the
same calls the runner makes for the same :class:`~swarmgcs.runner.Request`; ``fly --tui``
switches to it when its mission has ended.

Exit codes: 0 closed by the operator; 2 a malformed connection string.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
from collections.abc import Callable
from typing import Any

from swarmgcs.link.gcs import GroundStation
from swarmgcs.link.urls import parse_urls
from swarmgcs.runner import Command, Request

PROG = "swarmgcs tui"

SAFE_COMMANDS = frozenset({Command.LAND_ALL, Command.RTL_ALL, Command.LAND, Command.RTL,
                           Command.DISARM})
"""What an operator may do without a mission (disarm only unforced: on the ground)."""


class LinkCommands:
    """Operator requests without a runner, carried out one at a time in arrival order.

    ``request`` is the same call as ``Runner.request`` (it only queues); ``run`` is the
    task that acts on the queue; events go to ``on_event(kind, fields)`` like the
    runner's, so the TUI shows what happened."""

    allowed = SAFE_COMMANDS

    def __init__(
        self,
        gcs: GroundStation,
        *,
        on_event: Callable[[str, dict[str, Any]], None] | None = None,
        clock: Callable[[], float] | None = None,
    ) -> None:
        self.gcs = gcs
        self.on_event = on_event
        self.clock = clock or gcs.now
        self._queue: asyncio.Queue[Request | None] = asyncio.Queue()
        self.done: list[tuple[Request, Any]] = []
        """Every request acted on, with its FleetResult (or the reason it was refused)."""

    def emit(self, kind: str, text: str, **fields: Any) -> None:
        if self.on_event is not None:
            self.on_event(kind, {"text": text, "mission_t": round(self.clock(), 2), **fields})

    def request(self, req: Request) -> None:
        """Queue an operator command; refuse (with an event) what needs a mission."""
        if req.command not in self.allowed:
            self.emit("refused", f"{req.command.value}: needs a running mission")
            self.done.append((req, "refused"))
            return
        if req.command is Command.DISARM and req.force:
            self.emit("refused", "forced disarm: not without a mission (land the vehicles)")
            self.done.append((req, "refused"))
            return
        self._queue.put_nowait(req)

    def close(self) -> None:
        """Let ``run`` finish once what is queued has been acted on."""
        self._queue.put_nowait(None)

    async def idle(self) -> None:
        """Wait until every queued request has been acted on."""
        await self._queue.join()

    async def run(self) -> None:
        while True:
            req = await self._queue.get()
            try:
                if req is None:
                    return
                try:
                    self.done.append((req, await self._act(req)))
                except Exception as exc:  # reported to the operator; the next one still runs
                    self.emit("warning", f"{req.command.value} failed: {exc}")
                    self.done.append((req, exc))
            finally:
                self._queue.task_done()

    def _flying(self) -> list[int]:
        t = self.gcs.table
        ids = t.sysids
        keep = t.armed & ~t.lost
        return [int(s) for s in ids[keep]]

    async def _act(self, req: Request) -> Any:
        c, fleet = req.command, self.gcs.fleet
        if c is Command.DISARM:
            ids = list(req.sysids)
            res = await fleet.disarm(ids, force=False, check=False)
            self.emit("disarm", f"disarm {ids}: ok {res.succeeded}, "
                      f"failed {[f'{s}: {res.errors[s]}' for s in res.failed]}")
            return res
        ids = self._flying() if c in (Command.LAND_ALL, Command.RTL_ALL) else list(req.sysids)
        how = "land" if c in (Command.LAND_ALL, Command.LAND) else "rtl"
        self.gcs.stop_setpoints(ids)
        res = await (fleet.land if how == "land" else fleet.rtl)(ids, check=False)
        self.emit("vehicles_out", f"{how} vehicles {ids}: {len(res.succeeded)} ok, "
                  f"failed {res.failed}", sysids=ids)
        return res


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--connect", required=True, metavar="URLS",
                        help="vehicles to watch (comma-separated connection strings)")
    parser.add_argument("--origin", default=None, metavar="LAT,LON,ALT",
                        help="mission frame origin (default: the first vehicle's home)")
    parser.add_argument("--system-id", type=int, default=255,
                        help="our MAVLink system id (default 255, as ArduPilot's MAV_GCS_SYSID)")


def run(args: argparse.Namespace) -> int:
    try:
        parse_urls(args.connect)
        origin = None
        if args.origin:
            lat, lon, alt = (float(x) for x in args.origin.split(","))
            origin = (lat, lon, alt)
    except ValueError as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 2
    return asyncio.run(monitor(args.connect, origin=origin, system_id=args.system_id))


async def monitor(urls: str, *, origin=None, system_id: int = 255, headless: bool = False,
                  size: tuple[int, int] | None = None) -> int:
    from .app import SwarmApp
    from .model import LiveSource

    async with GroundStation(urls, origin=origin, system_id=system_id) as gcs:
        source = LiveSource(gcs)
        commands = LinkCommands(gcs, on_event=source.feed.push_runner, clock=source.now)
        app = SwarmApp(source, commands, allowed=commands.allowed)
        async with asyncio.TaskGroup() as tg:
            tg.create_task(commands.run())
            try:
                await app.run_async(headless=headless, size=size)
            finally:
                commands.close()
        armed = int(gcs.table.armed.sum())
        print(f"{PROG}: watched {len(gcs.table)} vehicles; {armed} armed at the end")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m swarmgcs.tui.monitor`` (what ``swarmgcs tui`` runs)."""
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    from swarmgcs.tui import monitor as _module  # one copy of the module, not two

    sys.exit(_module.main())
