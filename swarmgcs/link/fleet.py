"""Fleet operations: one command on many vehicles at once, every outcome kept.

``FleetOperations.run`` runs a per-vehicle operation on all (or the selected) vehicles
concurrently and returns a ``FleetResult`` holding each vehicle's return value or
exception; with ``check=True`` it raises ``FleetError`` after all have finished if any
failed, naming them grouped by reason. The shorthands (``arm``, ``set_mode``, ``takeoff``,
...) run the ``Commander``'s per-vehicle commands.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

from swarmgcs.ids import grouped_lines

from .commander import Commander
from .commands import LinkError
from .modes import FlightMode, ModeIntent

__all__ = ["FleetError", "FleetOperations", "FleetResult", "error_reason"]

T = TypeVar("T")


class FleetError(LinkError):
    """Some vehicles of a fleet operation failed; ``result`` has every vehicle's outcome."""

    def __init__(self, result: FleetResult) -> None:
        self.result = result
        super().__init__(
            f"{result.operation}: {len(result.errors)} of {len(result)} vehicles failed: "
            + grouped_lines(result.reasons())
        )


@dataclass
class FleetResult(Mapping[int, Any]):
    """Each vehicle's outcome of a fleet operation: its return value or its exception."""

    operation: str
    returned: dict[int, Any]
    """System id -> the value its operation returned."""
    errors: dict[int, BaseException]
    """System id -> the exception its operation raised."""

    def __getitem__(self, sysid: int) -> Any:
        if sysid in self.errors:
            return self.errors[sysid]
        return self.returned[sysid]

    def __iter__(self):
        return iter(sorted({*self.returned, *self.errors}))

    def __len__(self) -> int:
        return len(self.returned) + len(self.errors)

    @property
    def ok(self) -> bool:
        return not self.errors

    @property
    def succeeded(self) -> list[int]:
        return sorted(self.returned)

    @property
    def failed(self) -> list[int]:
        return sorted(self.errors)

    def reasons(self) -> dict[int, str]:
        """System id -> why it failed, without the "vehicle N:" prefix (for grouping)."""
        return {s: error_reason(e) for s, e in self.errors.items()}

    def raise_on_failure(self) -> FleetResult:
        if self.errors:
            raise FleetError(self)
        return self


class FleetOperations:
    """Run one command on all (or selected) vehicles concurrently.

    Each method returns a FleetResult; with ``check=True`` (the default) it raises
    FleetError after every vehicle has finished if any failed, so a partial failure is
    never silent. ``sysids=None`` means every vehicle in the table.
    """

    def __init__(self, vehicles: Commander) -> None:
        self._vehicles = vehicles

    async def run(
        self,
        operation: str,
        op: Callable[[int], Awaitable[T]],
        sysids: Iterable[int] | None = None,
        *,
        check: bool = True,
        limit: int | None = None,
    ) -> FleetResult:
        ids = self._vehicles.sysids() if sysids is None else [int(s) for s in sysids]
        values: dict[int, Any] = {}
        errors: dict[int, BaseException] = {}
        sem = asyncio.Semaphore(limit) if limit else None

        async def one(sysid: int) -> None:
            try:
                if sem is None:
                    values[sysid] = await op(sysid)
                else:
                    async with sem:
                        values[sysid] = await op(sysid)
            except Exception as exc:  # collected, reported below: never lost
                errors[sysid] = exc

        async with asyncio.TaskGroup() as tg:
            for s in ids:
                tg.create_task(one(s))
        result = FleetResult(operation, values, errors)
        return result.raise_on_failure() if check else result

    async def set_mode(self, mode: FlightMode | ModeIntent | str, sysids=None, **kw) -> FleetResult:
        return await self.run(
            f"set mode {mode}", lambda s: self._vehicles.set_mode(s, mode), sysids, **kw
        )

    async def set_takeoff_mode(self, sysids=None, **kw) -> FleetResult:
        """Each vehicle in its family's take-off mode (``AutopilotFamily.takeoff_intent``)."""
        return await self.run(
            "set the take-off mode", self._vehicles.set_takeoff_mode, sysids, **kw
        )

    async def arm(self, sysids=None, **kw) -> FleetResult:
        return await self.run("arm", self._vehicles.arm, sysids, **kw)

    async def arm_when_ready(self, sysids=None, *, on_refused=None, **kw) -> FleetResult:
        return await self.run(
            "arm", lambda s: self._vehicles.arm_when_ready(s, on_refused=on_refused), sysids, **kw
        )

    async def disarm(self, sysids=None, *, force: bool = False, **kw) -> FleetResult:
        return await self.run(
            "disarm", lambda s: self._vehicles.disarm(s, force=force), sysids, **kw
        )

    async def takeoff(self, altitude: float, sysids=None, **kw) -> FleetResult:
        return await self.run(
            f"take off to {altitude:g} m",
            lambda s: self._vehicles.takeoff(s, altitude),
            sysids,
            **kw,
        )

    async def land(self, sysids=None, **kw) -> FleetResult:
        return await self.run("land", self._vehicles.land, sysids, **kw)

    async def rtl(self, sysids=None, **kw) -> FleetResult:
        return await self.run("return to launch", self._vehicles.rtl, sysids, **kw)

    async def set_param(self, name: str, value: float, sysids=None, **kw) -> FleetResult:
        return await self.run(
            f"set {name}", lambda s: self._vehicles.set_param(s, name, value), sysids, **kw
        )

    async def get_param(self, name: str, sysids=None, **kw) -> FleetResult:
        return await self.run(
            f"get {name}", lambda s: self._vehicles.get_param(s, name), sysids, **kw
        )

    async def set_message_interval(
        self, message: str | int, rate_hz: float | None, sysids=None, **kw
    ) -> FleetResult:
        return await self.run(
            f"set {message} interval",
            lambda s: self._vehicles.set_message_interval(s, message, rate_hz),
            sysids,
            **kw,
        )


def error_reason(exc: BaseException) -> str:
    """What went wrong for one vehicle, without its id (so vehicles can be grouped)."""
    text = str(exc)
    prefix = f"vehicle {getattr(exc, 'sysid', '')}: "
    return text.removeprefix(prefix) or type(exc).__name__
