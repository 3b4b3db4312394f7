"""Finding a block of consecutive free UDP (or TCP) ports on this machine.

The embedded SITL puts vehicle i on base + i - 1, so a flight (and every test or
benchmark that starts a SITL) needs ``count`` consecutive free ports. A port is free
if it can be bound; it is released again at once, for the SITL to bind.
"""

from __future__ import annotations

import random
import socket


def first_busy_port(
    base: int, count: int, host: str = "127.0.0.1", kind: int = socket.SOCK_DGRAM
) -> int | None:
    """The first port of base..base+count-1 that ``host`` cannot bind (``kind``: UDP's
    SOCK_DGRAM or TCP's SOCK_STREAM); None if all are free."""
    socks = []
    try:
        for port in range(base, base + count):
            s = socket.socket(socket.AF_INET, kind)
            socks.append(s)
            try:
                s.bind((host, port))
            except OSError:
                return port
        return None
    finally:
        for s in socks:
            s.close()


def free_udp_block(
    count: int,
    start: int | None = None,
    *,
    low: int = 20000,
    high: int = 60000,
    host: str = "127.0.0.1",
    kind: int = socket.SOCK_DGRAM,
) -> int:
    """A base port whose ``count`` consecutive UDP ports (TCP with ``kind=SOCK_STREAM``)
    are free on ``host``.

    With ``start``: the first such block at or above it (what an operator expects of
    the mission's base port). Without: a random block in [low, high), so parallel
    test runs do not pick the same ports. Raises OSError when there is none.
    """
    what = "TCP" if kind == socket.SOCK_STREAM else "UDP"
    if start is not None:
        base = start
        while base + count <= 65535:
            busy = first_busy_port(base, count, host, kind)
            if busy is None:
                return base
            base = busy + 1
        raise OSError(f"no block of {count} free {what} ports on {host} above {start}")
    rng = random.Random()
    for _ in range(200):
        base = rng.randrange(low, high - count)
        if first_busy_port(base, count, host, kind) is None:
            return base
    raise OSError(f"no block of {count} free {what} ports on {host} in {low}-{high}")


def free_tcp_block(count: int, start: int | None = None, **kw) -> int:
    """``free_udp_block`` for TCP ports (a SITL listening as ArduPilot SITL does)."""
    return free_udp_block(count, start, kind=socket.SOCK_STREAM, **kw)
