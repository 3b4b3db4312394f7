"""Commands with acknowledgement: typed errors, the wait registry, retries on a monotonic clock.

The pattern (Skybrush server's "expect packet"): register the future that the reply will
fulfil *before* the command goes out, so a reply that comes back faster than the sender
resumes is never missed; resend on a per-attempt timeout measured on the loop's monotonic
clock; raise a typed error that carries the vehicle's MAV_RESULT.

Nothing here touches a socket: ``run_command`` is given a ``send(attempt)`` callable.
"""

from __future__ import annotations

import asyncio
import math
import struct
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from swarmgcs.clock import MissionClock

__all__ = [
    "REASON_SEVERITY",
    "CommandError",
    "CommandTimeout",
    "Confirmed",
    "Expectations",
    "LinkError",
    "MavResult",
    "ParamError",
    "RoundTrip",
    "UnknownVehicleError",
    "command_name",
    "decode_param_value",
    "encode_param_value",
    "run_command",
]

MIN_WAIT_S = 0.3
"""s: the shortest wait for an answer, however fast the link (the vehicle needs time too)."""
REFUSAL_GRACE_S = 1.5
"""s: how long a refused re-sent copy waits for the state to show the first copy worked
(a HEARTBEAT comes every second; a climb shows within half a second)."""
REASON_SEVERITY = mav.MAV_SEVERITY_WARNING
"""STATUSTEXT at this severity or worse (lower) explains a refusal ("Arm: GCS failsafe on")."""


class MavResult(IntEnum):
    """COMMAND_ACK.result (MAV_RESULT)."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5
    CANCELLED = 6
    COMMAND_LONG_ONLY = 7
    COMMAND_INT_ONLY = 8
    UNSUPPORTED_MAV_FRAME = 9

    @classmethod
    def _missing_(cls, value: object) -> MavResult | None:
        if isinstance(value, int):  # a newer autopilot's result: keep the number, name it
            obj = int.__new__(cls, value)
            obj._name_ = f"UNKNOWN_{value}"
            obj._value_ = value
            return obj
        return None


def command_name(command: int) -> str:
    """MAV_CMD number -> its name without the prefix (``NAV_TAKEOFF``), or the number."""
    entry = mav.enums["MAV_CMD"].get(command)
    if entry is None or entry.name.endswith("ENUM_END"):
        return str(command)
    return entry.name.removeprefix("MAV_CMD_")


class LinkError(Exception):
    """Base of the link layer's errors."""


class UnknownVehicleError(LinkError, KeyError):
    """A command names a system id the ground station has not heard."""

    def __init__(self, sysid: int) -> None:
        super().__init__(f"no vehicle with system id {sysid} has been heard")
        self.sysid = sysid

    def __str__(self) -> str:
        return str(self.args[0])


class CommandError(LinkError):
    """The vehicle answered the command with a result other than ACCEPTED."""

    def __init__(self, sysid: int, command: int, result: MavResult | int, reason: str = "") -> None:
        self.sysid = sysid
        self.command = command
        self.result = MavResult(result)
        self.reason = reason
        """The vehicle's own words (its STATUSTEXT around the refusal); "" when it said none."""
        super().__init__(sysid, command, self.result)

    def __str__(self) -> str:
        text = f"vehicle {self.sysid}: {command_name(self.command)} refused with MAV_RESULT "
        text += self.result.name
        return f"{text} ({self.reason})" if self.reason else text


class CommandTimeout(LinkError, TimeoutError):  # noqa: N818 - the name the project uses
    """No acknowledgement (nor the state it asks for) after every attempt."""

    def __init__(self, sysid: int, command: int, attempts: int, timeout: float) -> None:
        self.sysid = sysid
        self.command = command
        self.attempts = attempts
        self.timeout = timeout
        """s: from the first attempt to giving up."""
        super().__init__(
            f"vehicle {sysid}: no COMMAND_ACK for {command_name(command)} after "
            f"{attempts} attempt(s) in {timeout:.3g} s"
        )


class ParamError(LinkError):
    """A parameter could not be read or the vehicle did not take the value written."""

    def __init__(self, sysid: int, name: str, reason: str) -> None:
        self.sysid = sysid
        self.name = name
        self.reason = reason
        super().__init__(f"vehicle {sysid}: parameter {name}: {reason}")


class Expectations:
    """Futures waiting for a reply, keyed by what the reply will be recognised by
    (``("ack", sysid, command)``, ``("param", sysid, name)``). Several waiters may share a
    key; a reply fulfils all of them."""

    def __init__(self) -> None:
        self._waiting: dict[Hashable, list[asyncio.Future[Any]]] = {}
        self._locks: dict[Hashable, asyncio.Lock] = {}

    def expect(self, key: Hashable) -> asyncio.Future[Any]:
        """Register and return a future for the next reply with this key."""
        fut: asyncio.Future[Any] = asyncio.get_running_loop().create_future()
        self._waiting.setdefault(key, []).append(fut)
        return fut

    def fulfil(self, key: Hashable, value: Any) -> bool:
        """Hand a reply to everyone waiting for it; False when nobody was."""
        futs = self._waiting.pop(key, None)
        if not futs:
            return False
        for f in futs:
            if not f.done():
                f.set_result(value)
        return True

    def discard(self, key: Hashable, fut: asyncio.Future[Any]) -> None:
        """Stop waiting (timeout, cancel): forget this future."""
        futs = self._waiting.get(key)
        if futs and fut in futs:
            futs.remove(fut)
            if not futs:
                del self._waiting[key]
        if not fut.done():
            fut.cancel()

    def lock(self, key: Hashable) -> asyncio.Lock:
        """One command of a kind in flight per vehicle: replies cannot be told apart."""
        lk = self._locks.get(key)
        if lk is None:
            lk = self._locks[key] = asyncio.Lock()
        return lk

    def __len__(self) -> int:
        return sum(len(v) for v in self._waiting.values())


@dataclass(frozen=True, slots=True)
class Confirmed:
    """A command found done by the vehicle's own state (HEARTBEAT mode or armed bit, its
    climb) rather than by its COMMAND_ACK: the ACK was lost, or a re-sent copy was refused
    because the first had already taken effect."""

    sysid: int
    command: int
    result: MavResult | None = None
    """The refusal the vehicle answered to a late copy, if any."""


class RoundTrip:
    """The command round trip measured on one vehicle's link (RFC 6298's smoothed mean and
    deviation; only first attempts are measured, as Karn's rule says, since an ACK after a
    resend cannot be matched to its copy)."""

    def __init__(self) -> None:
        self.srtt: float | None = None
        """s: smoothed round trip; None until the first sample."""
        self.rttvar = 0.0
        """s: smoothed mean deviation."""
        self.samples = 0

    def add(self, rtt: float) -> None:
        if rtt < 0:
            return
        self.samples += 1
        if self.srtt is None:
            self.srtt, self.rttvar = rtt, rtt / 2.0
            return
        self.rttvar = 0.75 * self.rttvar + 0.25 * abs(self.srtt - rtt)
        self.srtt = 0.875 * self.srtt + 0.125 * rtt

    def timeout(self, default: float, lo: float, hi: float) -> float:
        """s: how long to wait for an answer: srtt + 4 rttvar within [lo, hi]; ``default``
        before any sample."""
        if self.srtt is None:
            return default
        return min(hi, max(lo, self.srtt + 4.0 * self.rttvar))


async def run_command(
    expectations: Expectations,
    send: Callable[[int], None],
    sysid: int,
    command: int,
    *,
    timeout: float,
    retries: int,
    clock: MissionClock | Callable[[], float],
    progress_timeout: float | None = None,
    backoff: float = 1.0,
    max_timeout: float | None = None,
    budget: float | None = None,
    rtt: RoundTrip | None = None,
    done: Callable[[], bool] | None = None,
    poll: float = 0.05,
) -> Any:
    """Send a command and wait for its COMMAND_ACK; return the ACK when ACCEPTED.

    ``send(attempt)`` puts attempt 0, 1, ... on the wire (COMMAND_LONG's confirmation).
    The first attempt waits ``timeout`` seconds of ``clock`` (a MissionClock, or a callable
    giving seconds of the loop's own clock), or what ``rtt`` has measured on this link;
    each resend waits ``backoff`` times longer, up to ``max_timeout``; after ``retries``
    resends, or when ``budget`` seconds have gone, the command times out. IN_PROGRESS stops
    the resends and waits up to ``progress_timeout`` (default 10 * timeout) after each
    progress report for the final result.

    ``done()`` is the vehicle's state showing the command took effect (checked every
    ``poll`` s): when it holds, or when the vehicle refuses while it holds (a late copy of
    a command that already worked), the command is ``Confirmed`` without its ACK.
    Raises CommandError(result) or CommandTimeout.
    """
    if not isinstance(clock, MissionClock):
        clock = MissionClock(1.0, wall=clock)
    key = ("ack", sysid, command)
    progress_timeout = 10.0 * timeout if progress_timeout is None else progress_timeout
    hi = max(timeout, max_timeout if max_timeout is not None else timeout)
    wait = rtt.timeout(timeout, min(timeout, MIN_WAIT_S), hi) if rtt is not None else timeout
    start = clock.now()
    end = math.inf if budget is None else start + budget
    attempts = 0
    async with expectations.lock(key):
        fut = expectations.expect(key)  # registered before the first byte goes out
        try:
            while attempts <= retries and clock.now() < end:
                send(attempts)
                sent = clock.now()
                attempts += 1
                deadline = min(sent + wait, end)
                while True:
                    if done is not None and done():
                        return Confirmed(sysid, command)
                    remaining = deadline - clock.now()
                    if remaining <= 0:
                        break
                    step = remaining if done is None else min(remaining, poll)
                    if not await clock.wait({fut}, step):
                        continue  # re-check the clock: it, not the sleep, decides
                    ack = fut.result()
                    result = MavResult(ack.result)
                    if attempts == 1 and rtt is not None:
                        rtt.add(clock.now() - sent)
                    if result is MavResult.IN_PROGRESS:
                        fut = expectations.expect(key)
                        deadline = clock.now() + progress_timeout
                        end = max(end, deadline)
                        retries = -1  # no more resends: the vehicle is working on it
                        continue
                    if result is MavResult.ACCEPTED:
                        return ack
                    if done is not None and attempts > 1:
                        # a late copy refused: if the first took, the state shows it soon
                        if await clock.wait_until(done, max(wait, REFUSAL_GRACE_S), poll):
                            return Confirmed(sysid, command, result)
                    elif done is not None and done():
                        return Confirmed(sysid, command, result)
                    raise CommandError(sysid, command, result)
                wait = min(hi, wait * backoff)
            if done is not None and done():
                return Confirmed(sysid, command)
            raise CommandTimeout(sysid, command, attempts, clock.now() - start)
        finally:
            expectations.discard(key, fut)


# ---------------------------------------------------------------- parameter values
_INT_FORMATS = {
    mav.MAV_PARAM_TYPE_UINT8: "<B",
    mav.MAV_PARAM_TYPE_INT8: "<b",
    mav.MAV_PARAM_TYPE_UINT16: "<H",
    mav.MAV_PARAM_TYPE_INT16: "<h",
    mav.MAV_PARAM_TYPE_UINT32: "<I",
    mav.MAV_PARAM_TYPE_INT32: "<i",
}


def encode_param_value(value: float, param_type: int, *, bytewise: bool) -> float:
    """The float that goes in PARAM_SET.param_value. ArduPilot casts integers to float;
    PX4 copies the integer's bytes into the float (``bytewise``)."""
    if bytewise and param_type in _INT_FORMATS:
        raw = struct.pack(_INT_FORMATS[param_type], int(value)).ljust(4, b"\0")
        return struct.unpack("<f", raw)[0]
    return float(value)


def decode_param_value(value: float, param_type: int, *, bytewise: bool) -> float | int:
    """PARAM_VALUE.param_value -> the parameter's value (int for integer types)."""
    if param_type in _INT_FORMATS:
        if bytewise:
            fmt = _INT_FORMATS[param_type]
            raw = struct.pack("<f", value)[: struct.calcsize(fmt)]
            return struct.unpack(fmt, raw)[0]
        return round(value) if math.isfinite(value) else 0
    return float(value)
