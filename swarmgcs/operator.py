"""The operator's commands, and the one place they are carried out on vehicles.

:class:`Command` and :class:`Request` are what an operator asks: the TUI's keys, buttons
and command palette, ``fly``'s Ctrl-C and SIGTERM. :class:`VehicleActions` carries out the
requests that act on vehicles directly -- land or RTL a selection or all, disarm -- with
the ground station's fleet operations, and says what happened as an event. It has two
users, so there is one copy of this code:

- the :class:`~swarmgcs.runner.Runner`, with a mission: it also takes the vehicles out of
  the formation law, and handles what needs a mission itself (pause, resume, skip, the
  interrupt);
- :class:`~swarmgcs.tui.commands.LinkCommands`, without one (``swarmgcs tui --connect``,
  and ``fly --tui`` once its mission has ended): only :data:`SAFE_COMMANDS`.
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, Protocol

from swarmgcs.link.fleet import FleetResult

__all__ = ["SAFE_COMMANDS", "Command", "Request", "VehicleActions"]


class Command(enum.Enum):
    """What an operator can ask of a running mission (CLI signals and the TUI alike)."""

    PAUSE = "pause"
    """Hold every vehicle where it is; the stage's clock stops."""
    RESUME = "resume"
    SKIP = "skip"
    """End the current stage and go on to the next."""
    LAND_ALL = "land all"
    RTL_ALL = "rtl all"
    LAND = "land"
    """Land the selected vehicles; the others fly on without them."""
    RTL = "rtl"
    DISARM = "disarm"
    """Disarm the selected vehicles: only on the ground, unless forced."""
    INTERRUPT = "interrupt"
    """Ctrl-C / SIGTERM: hold, then land (or RTL) as the mission's safety.end says."""


@dataclass(frozen=True)
class Request:
    command: Command
    sysids: tuple[int, ...] = ()
    force: bool = False


SAFE_COMMANDS = frozenset({Command.LAND_ALL, Command.RTL_ALL, Command.LAND, Command.RTL,
                           Command.DISARM})  # fmt: skip
"""What an operator may do without a mission (disarm only unforced: on the ground)."""

_LANDING = frozenset({Command.LAND, Command.LAND_ALL})
_RETURNING = frozenset({Command.RTL, Command.RTL_ALL})


class Emit(Protocol):
    def __call__(self, kind: str, text: str = "", **fields: Any) -> None: ...


class VehicleActions:
    """Land, RTL or disarm vehicles through ``gcs.fleet``, each told as one event through
    ``emit(kind, text, **fields)`` (the runner's or the TUI's). Errors are not raised: the
    FleetResult says which vehicles did not do it and why, and so does the event."""

    def __init__(self, gcs: Any, emit: Emit | Callable[..., None]) -> None:
        self.gcs = gcs
        self.emit = emit

    async def take_out(self, how: Command, ids: Iterable[int]) -> FleetResult:
        """LAND (``Command.LAND`` / ``LAND_ALL``) or RTL (``RTL`` / ``RTL_ALL``) ``ids``.
        Their setpoints stop first, so no keep-alive follows the mode change."""
        if how not in _LANDING | _RETURNING:
            raise ValueError(f"{how.value} is not a land or RTL command")
        ids = list(ids)
        verb = "land" if how in _LANDING else "rtl"
        self.gcs.stop_setpoints(ids)
        fleet = self.gcs.fleet.land if verb == "land" else self.gcs.fleet.rtl
        res = await fleet(ids, check=False)
        self.emit(
            "vehicles_out",
            f"{verb} vehicles {ids}: {len(res.succeeded)} ok, failed {res.failed}",
            sysids=ids,
        )
        return res

    async def disarm(self, ids: Iterable[int], *, force: bool = False) -> FleetResult:
        """Disarm ``ids``: the autopilot refuses it in the air unless ``force``."""
        ids = list(ids)
        res = await self.gcs.fleet.disarm(ids, force=force, check=False)
        self.emit(
            "disarm",
            f"disarm {ids}: ok {res.succeeded}, "
            f"failed {[f'{s}: {res.errors[s]}' for s in res.failed]}",
        )
        return res
