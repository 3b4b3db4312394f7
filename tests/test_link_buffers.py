"""The ground station's UDP receive buffers share one budget: when it falls behind (its CPU
taken), the kernel drops the datagrams it cannot hold, as a radio would, rather than
queueing a minute of telemetry on hundreds of vehicle sockets (which made every ACK and
position a minute late at 260 vehicles)."""

from __future__ import annotations

import asyncio
import socket
import time

from pymavlink.dialects.v20 import ardupilotmega as mav

from swarmgcs.link.gcs import GroundStation
from swarmgcs.link.transports import (
    MIN_RECEIVE_BUFFER_BYTES,
    RECEIVE_BUDGET_BYTES,
    SOCKET_BUFFER_BYTES,
    receive_buffer_bytes,
)


def test_the_budget_is_shared_equally_within_bounds():
    assert receive_buffer_bytes(1) == RECEIVE_BUDGET_BYTES
    assert receive_buffer_bytes(0) == RECEIVE_BUDGET_BYTES
    assert receive_buffer_bytes(20) == RECEIVE_BUDGET_BYTES // 20
    assert receive_buffer_bytes(260) == MIN_RECEIVE_BUFFER_BYTES
    assert receive_buffer_bytes(5000) == MIN_RECEIVE_BUFFER_BYTES
    assert RECEIVE_BUDGET_BYTES <= SOCKET_BUFFER_BYTES


def _heartbeat() -> bytes:
    m = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    return mav.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3).pack(m)


def test_a_stalled_ground_station_holds_about_a_second_and_a_half_per_vehicle_not_a_minute():
    # 260 vehicle ports (udpout, one socket each); each "vehicle" sends a minute of telemetry
    # at 15 datagrams/s while the ground station's loop is stalled: what it finds queued
    # afterwards is bounded by the shared budget
    async def main() -> tuple[int, int, int]:
        senders = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(260)]
        for s in senders:
            s.bind(("127.0.0.1", 0))
        urls = ",".join(f"udpout:127.0.0.1:{s.getsockname()[1]}" for s in senders)
        async with GroundStation(urls, heartbeat_period=3600.0) as gcs:
            conns = gcs.connections
            rcvbuf = (
                conns[0]
                ._transport.get_extra_info("socket")
                .getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
            )
            addrs = [c._transport.get_extra_info("sockname") for c in conns]
            frame = _heartbeat()
            before = sum(c.packets_in for c in conns)
            for s, addr in zip(senders, addrs, strict=True):
                for _ in range(15 * 60):  # the loop is not running: a stall
                    s.sendto(frame, addr)
            time.sleep(0.2)
            for _ in range(50):  # now let it read what the kernel kept
                await asyncio.sleep(0.01)
            got = sum(c.packets_in for c in conns) - before
            per_socket = max(c.packets_in for c in conns)
        for s in senders:
            s.close()
        return rcvbuf, got, per_socket

    rcvbuf, got, per_socket = asyncio.run(main())
    assert rcvbuf <= 2 * MIN_RECEIVE_BUFFER_BYTES  # the kernel doubles what is asked
    assert per_socket <= 40, per_socket  # about 19 small datagrams: ~1.5 s at 15/s, not 60 s
    assert got >= 260, got  # and something from every vehicle still gets through
