"""swarmgcs/operator.py: the one place a land, RTL or disarm of vehicles is carried out
(the runner and the TUI's LinkCommands both call it)."""

from __future__ import annotations

import asyncio

import pytest

from swarmgcs.link.commands import CommandError, MavResult
from swarmgcs.link.fleet import FleetResult
from swarmgcs.operator import SAFE_COMMANDS, Command, VehicleActions


class FakeFleet:
    """Records the calls; vehicle 3 refuses everything (MAV_RESULT_DENIED)."""

    def __init__(self, calls: list) -> None:
        self.calls = calls

    def _do(self, what: str, ids: list[int], **kw) -> FleetResult:
        self.calls.append((what, list(ids), kw))
        ok = {s: None for s in ids if s != 3}
        bad = {s: CommandError(s, 400, MavResult.DENIED) for s in ids if s == 3}
        return FleetResult(what, ok, bad)

    async def land(self, ids, check=True):
        return self._do("land", ids, check=check)

    async def rtl(self, ids, check=True):
        return self._do("rtl", ids, check=check)

    async def disarm(self, ids, force=False, check=True):
        return self._do("disarm", ids, force=force, check=check)


class FakeGcs:
    def __init__(self) -> None:
        self.calls: list = []
        self.fleet = FakeFleet(self.calls)

    def stop_setpoints(self, ids) -> None:
        self.calls.append(("stop_setpoints", list(ids), {}))


def actions():
    gcs, events = FakeGcs(), []

    def emit(kind: str, text: str = "", **fields) -> None:
        events.append((kind, text, fields))

    return gcs, events, VehicleActions(gcs, emit)


@pytest.mark.parametrize(
    ("how", "mode"),
    [(Command.LAND, "land"), (Command.LAND_ALL, "land"), (Command.RTL, "rtl"),
     (Command.RTL_ALL, "rtl")],
)  # fmt: skip
def test_take_out_stops_the_setpoints_first_then_changes_the_mode_and_says_so(how, mode):
    gcs, events, act = actions()
    res = asyncio.run(act.take_out(how, (1, 2, 3)))
    assert gcs.calls == [("stop_setpoints", [1, 2, 3], {}), (mode, [1, 2, 3], {"check": False})]
    assert res.succeeded == [1, 2] and res.failed == [3]
    assert events == [("vehicles_out", f"{mode} vehicles [1, 2, 3]: 2 ok, failed [3]",
                       {"sysids": [1, 2, 3]})]  # fmt: skip


def test_disarm_passes_force_and_names_each_refusal():
    gcs, events, act = actions()
    asyncio.run(act.disarm([2, 3], force=True))
    assert gcs.calls == [("disarm", [2, 3], {"force": True, "check": False})]
    (kind, text, _), = events
    assert kind == "disarm" and text.startswith("disarm [2, 3]: ok [2], failed ['3: ")
    assert "DENIED" in text


@pytest.mark.parametrize("c", [Command.PAUSE, Command.SKIP, Command.DISARM, Command.INTERRUPT])
def test_only_land_and_rtl_take_vehicles_out(c):
    gcs, events, act = actions()
    with pytest.raises(ValueError, match=c.value):
        asyncio.run(act.take_out(c, [1]))
    assert gcs.calls == [] and events == []


def test_the_safe_commands_are_the_ones_that_need_no_mission():
    without_a_mission = {Command.LAND_ALL, Command.RTL_ALL, Command.LAND, Command.RTL,
                         Command.DISARM}  # fmt: skip
    assert without_a_mission == SAFE_COMMANDS
