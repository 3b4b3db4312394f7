"""Finding a block of consecutive free UDP ports on this machine.

The embedded SITL puts vehicle i on base + i - 1, so a flight (and every test or
benchmark that starts a SITL) needs ``count`` consecutive free ports. A port is free
if it can be bound; it is released again at once, for the SITL to bind.
"""

from __future__ import annotations

import random
import socket


def first_busy_port(base: int, count: int, host: str = "127.0.0.1") -> int | None:
    """The first port of base..base+count-1 that ``host`` cannot bind; None if all are free."""
    socks = []
    try:
        for port in range(base, base + count):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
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
) -> int:
    """A base port whose ``count`` consecutive UDP ports are free on ``host``.

    With ``start``: the first such block at or above it (what an operator expects of
    the mission's base port). Without: a random block in [low, high), so parallel
    test runs do not pick the same ports. Raises OSError when there is none.
    """
    if start is not None:
        base = start
        while base + count <= 65535:
            busy = first_busy_port(base, count, host)
            if busy is None:
                return base
            base = busy + 1
        raise OSError(f"no block of {count} free UDP ports on {host} above {start}")
    rng = random.Random()
    for _ in range(200):
        base = rng.randrange(low, high - count)
        if first_busy_port(base, count, host) is None:
            return base
    raise OSError(f"no block of {count} free UDP ports on {host} in {low}-{high}")
