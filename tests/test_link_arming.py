"""Arming as real vehicles allow it, duplicate system ids, and parameters with two spellings,
against fake vehicles (tests/fakevehicle.py) over real UDP on 127.0.0.1."""

from __future__ import annotations

import asyncio
import itertools
import time
from pathlib import Path

import pytest
from fakevehicle import HOME, FakeFleet, FakeVehicle, FleetThread, free_port_block
from pymavlink.dialects.v20 import ardupilotmega as mav

from swarmgcs import cli
from swarmgcs.geo import MissionFrame
from swarmgcs.ids import compact_ids, grouped_lines
from swarmgcs.link import CommandError, EventKind, GroundStation, MavResult

pytestmark = pytest.mark.slow  # fake vehicles over real UDP, in real time

ORIGIN = MissionFrame(*HOME)


def run(coro, timeout: float = 40.0):
    return asyncio.run(asyncio.wait_for(coro, timeout))


def test_compact_ids_and_grouped_reasons():
    assert compact_ids([7, 1, 2, 3, 9, 10]) == "1-3, 7, 9-10"
    line = grouped_lines({1: "Arm: GCS failsafe on", 2: "Arm: GCS failsafe on", 5: "no ACK"})
    assert line == "vehicles 1-2: Arm: GCS failsafe on; vehicle 5: no ACK"


async def _eight_with_one_id() -> None:
    fleet = FakeFleet([FakeVehicle(1, offset_m=(6.0 * i, 0.0)) for i in range(8)])
    ports = await fleet.serve_each()
    urls = [f"udpout:127.0.0.1:{p}" for p in ports]
    async with fleet, GroundStation(urls, origin=ORIGIN) as gcs:
        assert await gcs.wait_until(lambda: len(gcs.duplicate_ids().get(1, ())) == 8, 5.0)
        assert gcs.sysids() == [1]  # one row: the eight are indistinguishable by id
        dup = gcs.duplicate_ids()
        assert sorted(dup[1]) == sorted(urls)
        line = gcs.describe_duplicates()
        assert "\n" not in line
        assert line.startswith("system id 1 is used by 8 vehicles (")
        assert all(u in line for u in urls)
        assert "MAV_SYSID" in line and "SYSID_THISMAV" in line
        kinds = [e.kind for e in gcs.events]
        assert kinds.count(EventKind.DUPLICATE_ID) == 7  # one per connection found sharing
        assert kinds.count(EventKind.REROUTED) == 0  # no flood of route flips


def test_eight_vehicles_sharing_system_id_1_are_named():
    run(_eight_with_one_id())


def test_fly_refuses_eight_vehicles_with_one_system_id(tmp_path: Path, capsys):
    ports = free_port_block(8)
    fleet = FakeFleet([FakeVehicle(1, offset_m=(6.0 * i, 0.0)) for i in range(8)])
    urls = ", ".join(f'"udpout:127.0.0.1:{p}"' for p in ports)
    mission = Path("missions/field_ardupilot.toml").read_text()
    start = mission.index("vehicles = [")
    end = mission.index("]\n", start)
    path = tmp_path / "dup.toml"
    path.write_text(mission[:start] + f"vehicles = [{urls}" + mission[end:])
    with FleetThread(fleet, ports):
        start = time.monotonic()
        code = cli.main(["fly", str(path), "--log-dir", str(tmp_path / "flights"), "--no-report"])
        took = time.monotonic() - start
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert took < 10.0  # refused at once, not after the 30 s wait for eight vehicles
    assert len(err) == 1, err
    assert err[0].startswith("swarmgcs fly: system id 1 is used by 8 vehicles (")
    assert all(f":{p}" in err[0] for p in ports)
    assert not any(v.armed for v in fleet.vehicles)


async def _param_spellings() -> None:
    fleet = FakeFleet.make(2)
    ports = await fleet.serve_each()
    fleet.vehicles[1].params["MAV_GCS_SYSID"] = fleet.vehicles[1].params.pop("SYSID_MYGCS")
    urls = [f"udpout:127.0.0.1:{p}" for p in ports]
    async with fleet, GroundStation(urls, origin=ORIGIN) as gcs:
        await gcs.wait_ready(count=2, timeout=5)
        t0 = gcs.now()
        old = await gcs.get_param_any(1, ("MAV_GCS_SYSID", "SYSID_MYGCS"))
        new = await gcs.get_param_any(2, ("MAV_GCS_SYSID", "SYSID_MYGCS"))
        took = gcs.now() - t0
        assert old == ("SYSID_MYGCS", 255)
        assert new == ("MAV_GCS_SYSID", 255)
        # the missing spelling is never waited for (its timeout is 4 x 1 s)
        assert took < 1.0


def test_parameter_read_by_either_spelling_without_waiting_for_the_missing_one():
    run(_param_spellings())


async def _arm_waits_and_retries() -> None:
    fleet = FakeFleet.make(2)
    ports = await fleet.serve_each()
    v2 = fleet.by_sysid(2)
    v2.refuse[mav.MAV_CMD_COMPONENT_ARM_DISARM] = mav.MAV_RESULT_FAILED
    urls = [f"udpout:127.0.0.1:{p}" for p in ports]
    refusals: list[tuple[int, MavResult, float]] = []
    async with fleet, GroundStation(urls, origin=ORIGIN, arm_retry_period=0.3) as gcs:
        await gcs.wait_for_vehicles(count=2, timeout=5)
        heard_at = {s: float(gcs.table.first_heard[gcs.table.row_of(s)]) for s in (1, 2)}

        def on_refused(sysid: int, exc: CommandError) -> None:
            refusals.append((sysid, exc.result, gcs.now()))
            if len(refusals) == 3:  # the refusal clears after the third attempt
                del v2.refuse[mav.MAV_CMD_COMPONENT_ARM_DISARM]

        res = await gcs.fleet.arm_when_ready([1, 2], on_refused=on_refused, check=False)
        armed_at = gcs.now()
        assert res.ok, res.errors
        assert all(v.armed for v in fleet.vehicles)
        # nobody was armed before our heartbeats had gone out for a second after hearing it
        assert min(armed_at - heard_at[s] for s in (1, 2)) >= gcs.config.heard_us
        assert [(s, r) for s, r, _ in refusals] == [(2, MavResult.FAILED)] * 3
        gaps = [b[2] - a[2] for a, b in itertools.pairwise(refusals)]
        assert all(g >= 0.3 for g in gaps), gaps  # retried after the pause, not in a burst


def test_arming_waits_for_our_heartbeats_and_retries_a_refusal_that_clears():
    run(_arm_waits_and_retries())


async def _arm_gives_up() -> None:
    fleet = FakeFleet.make(1)
    ports = await fleet.serve_each()
    fleet.vehicles[0].refuse[mav.MAV_CMD_COMPONENT_ARM_DISARM] = mav.MAV_RESULT_DENIED
    urls = [f"udpout:127.0.0.1:{p}" for p in ports]
    async with fleet, GroundStation(urls, origin=ORIGIN, arm_retry_period=0.2) as gcs:
        await gcs.wait_for_vehicles(count=1, timeout=5)
        t0 = gcs.now()
        try:
            await gcs.arm_when_ready(1, timeout=2.5)
        except CommandError as exc:
            assert exc.result is MavResult.DENIED
        else:
            raise AssertionError("a refusal that never clears must raise")
        took = gcs.now() - t0
        assert 2.0 <= took <= 4.0  # bounded by the timeout, not by the retries
        assert not fleet.vehicles[0].armed


def test_arming_refusal_that_never_clears_is_raised_after_the_timeout():
    run(_arm_gives_up())
