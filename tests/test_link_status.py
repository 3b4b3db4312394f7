"""`swarmgcs status` against five fake vehicles on a port range, through the real CLI."""

from __future__ import annotations

import asyncio
import re

import pytest
from fakevehicle import FakeFleet, FleetThread, free_port_block

from swarmgcs import cli
from swarmgcs.link import LinkError
from swarmgcs.link.state import VehicleTable
from swarmgcs.link.status import format_table
from swarmgcs.link.transports import SerialConnection
from swarmgcs.link.urls import parse_url

pytestmark = pytest.mark.slow  # fake vehicles over real UDP, in real time


def test_status_prints_the_five_vehicles_of_a_port_range(capsys):
    ports = free_port_block(5)
    fleet = FakeFleet.make(5)
    with FleetThread(fleet, ports):
        url = f"udpout:127.0.0.1:{ports[0]}-{ports[-1]}"
        code = cli.main(["status", "--connect", url, "--wait", "1.5"])
    out = capsys.readouterr().out
    assert code == 0, out
    rows = [line.split() for line in out.splitlines() if re.match(r"^\s+\d+ ", line)]
    assert [int(r[0]) for r in rows] == [1, 2, 3, 4, 5]
    for r in rows:
        assert r[1:6] == ["ArduPilot", "STABILIZE", "no", "3D", "14"], r
        assert float(r[8]) == pytest.approx(47.3977, abs=1e-3)  # position came in
        assert r[-1].endswith("s") and float(r[-1][:-1]) < 1.5  # heard just now
    assert "5 vehicles found" in out


def test_status_with_nobody_there_exits_1(capsys):
    (port,) = free_port_block(1)
    code = cli.main(["status", "--connect", f"udpout:127.0.0.1:{port}", "--wait", "0.3"])
    assert code == 1
    assert "0 vehicles found" in capsys.readouterr().out


def test_status_rejects_a_bad_url_in_one_line(capsys):
    code = cli.main(["status", "--connect", "udpout:127.0.0.1:99999", "--wait", "0"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and "udpout:127.0.0.1:99999" in err


def test_format_table_marks_lost_vehicles():
    t = VehicleTable()
    t.add(12)
    t.store["lost"][0] = True
    t.store["last_heard"][0] = 1.0
    text = format_table(t.states(), now=10.0)
    assert re.search(r"^\s+12 .* LOST$", text, re.M)
    assert text.endswith("1 vehicle found")


def test_serial_link_needs_pyserial_or_a_device():
    async def main():
        from swarmgcs.link.codec import Codec

        conn = SerialConnection(parse_url("/dev/swarmgcs-no-such-tty,57600")[0], Codec(), print)
        with pytest.raises(LinkError, match="serial"):
            await conn.open()

    asyncio.run(main())
