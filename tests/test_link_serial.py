"""The serial transport through a real pseudo-terminal pair (issue 12: it had never run).

The test's end of the pty is a vehicle written directly on pymavlink; the ground station
opens the other end as ``/dev/pts/N,57600`` through pyserial, as it opens a SiK radio.
"""

from __future__ import annotations

import asyncio
import os
import tty

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from swarmgcs.link import GroundStation, LinkError


def run(coro, timeout: float = 20.0):
    return asyncio.run(asyncio.wait_for(coro, timeout))


class PtyVehicle:
    """Two vehicles behind one radio: the master side of a pty, read and written raw."""

    def __init__(self) -> None:
        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.device = os.ttyname(slave)
        os.close(slave)  # pyserial opens it by name
        os.set_blocking(self.master, False)
        self.encoders = {s: mav.MAVLink(None, srcSystem=s, srcComponent=1) for s in (1, 2)}
        self.parser = mav.MAVLink(None)
        self.parser.robust_parsing = True
        self.received: list = []

    def send(self, sysid: int, msg) -> None:
        os.write(self.master, msg.pack(self.encoders[sysid]))

    def poll(self) -> None:
        try:
            data = os.read(self.master, 65536)
        except BlockingIOError:
            return
        for m in self.parser.parse_buffer(data) or []:
            self.received.append(m)

    def close(self) -> None:
        os.close(self.master)


async def _talk() -> None:
    v = PtyVehicle()
    stop = asyncio.Event()

    async def vehicle() -> None:
        t = 0
        while not stop.is_set():
            for s in (1, 2):
                v.send(s, mav.MAVLink_heartbeat_message(2, 3, 0x81, 4, 4, 3))
                v.send(s, mav.MAVLink_global_position_int_message(
                    t, 473977420 + s * 100, 85455940, 498000, 10000, 0, 0, 0, 0))
            v.poll()
            for m in list(v.received):
                if m.get_type() == "COMMAND_LONG":
                    v.received.remove(m)
                    ack = mav.MAVLink_command_ack_message(m.command, 0, 0, 0, 255, 190)
                    v.send(m.target_system, ack)
            t += 100
            await asyncio.sleep(0.1)

    task = asyncio.ensure_future(vehicle())
    try:
        async with GroundStation(f"{v.device},57600") as gcs:
            ids = await gcs.wait_for_vehicles(count=2, timeout=5.0, need_position=True)
            assert ids == [1, 2]
            assert gcs.state(2).lat == pytest.approx(47.3977620)
            ack = await gcs.command_long(1, mav.MAV_CMD_REQUEST_MESSAGE, 148)
            assert ack.result == 0
            await asyncio.sleep(1.2)  # our heartbeat goes out through the pty
            kinds = {m.get_type() for m in v.received}
            assert "HEARTBEAT" in kinds
            assert gcs.link_stats()["bytes_out"] > 0 and gcs.link_stats()["bad_frames"] == 0
    finally:
        stop.set()
        await task
        v.close()


def test_a_radio_on_a_pseudo_terminal_carries_two_vehicles_both_ways():
    run(_talk())


def test_a_missing_serial_device_is_one_clear_error():
    async def main():
        with pytest.raises(LinkError, match="cannot open serial device"):
            async with GroundStation("/dev/ttyNOPE0,57600"):
                pass

    run(main())
