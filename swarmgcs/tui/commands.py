"""The operator's commands without a runner: :class:`LinkCommands` and what it allows.

Two paths use it: ``swarmgcs tui`` (:mod:`swarmgcs.tui.monitor`), which watches vehicles
with no mission at all, and ``swarmgcs fly --tui`` (:class:`~swarmgcs.tui.app.FlySession`),
which switches to it when its mission has ended. The commands are the safe ones only:
land or RTL all or the selected vehicles, and disarm vehicles that are on the ground
(never forced). :class:`LinkCommands` carries them out with the ground station's fleet
operations through :class:`~swarmgcs.operator.VehicleActions`, the code the runner uses
for the same :class:`~swarmgcs.operator.Request`.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Any

from swarmgcs.link.gcs import GroundStation
from swarmgcs.operator import SAFE_COMMANDS, Command, Request, VehicleActions

__all__ = ["SAFE_COMMANDS", "LinkCommands"]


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
        self.actions = VehicleActions(gcs, self.emit)
        """The same land / RTL / disarm as a running mission's (swarmgcs/operator.py)."""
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
        c = req.command
        if c is Command.DISARM:
            return await self.actions.disarm(req.sysids, force=False)
        ids = self._flying() if c in (Command.LAND_ALL, Command.RTL_ALL) else list(req.sysids)
        return await self.actions.take_out(c, ids)
