"""Commands and parameters: one vehicle at a time, each answered or failed loudly.

``Commander`` sends COMMAND_LONG and waits for its COMMAND_ACK (resending on silence), and
when a vehicle refuses, it attaches the vehicle's own STATUSTEXT as the reason. It also
switches modes, arms, takes off and lands in the vehicle's autopilot family's terms
(``swarmgcs.link.autopilots``), sets message intervals, and reads and writes parameters
(PARAM_REQUEST_READ / PARAM_SET, confirmed by the PARAM_VALUE they cause). The ground
station owns one and answers its expectations from the inbound handlers.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from swarmgcs.clock import MissionClock

from .autopilots import AutopilotFamily, TakeoffError, family_of
from .codec import MAVLinkMessage
from .commands import (
    MIN_WAIT_S,
    CommandError,
    Confirmed,
    Expectations,
    LinkError,
    MavResult,
    ParamError,
    RoundTrip,
    UnknownVehicleError,
    decode_param_value,
    encode_param_value,
    run_command,
)
from .config import LinkConfig
from .modes import Autopilot, FlightMode, ModeIntent
from .setpoints import SetpointStreamer
from .state import VehicleTable
from .transports import Peer

__all__ = ["FORCE_DISARM_MAGIC", "Commander"]

FORCE_DISARM_MAGIC = 21196.0
"""COMPONENT_ARM_DISARM param2 that disarms in flight (ArduPilot and PX4)."""
_RETRYABLE = frozenset({MavResult.FAILED, MavResult.DENIED, MavResult.TEMPORARILY_REJECTED})
"""Arming refusals that may clear by themselves (GCS failsafe, EKF settling, pre-arm)."""
_NAN = math.nan


class Commander:
    """Commands and parameters to the vehicles of one ground station."""

    def __init__(
        self,
        table: VehicleTable,
        routes: Mapping[int, Peer],
        config: LinkConfig,
        clock: MissionClock,
        setpoints: SetpointStreamer,
        *,
        texts_since: Callable[[int, float], list[str]],
        heard_us: Callable[[int], bool],
    ) -> None:
        self.table = table
        self.routes = routes
        self.config = config
        self.clock = clock
        self.setpoints = setpoints
        self.expectations = Expectations()
        """Outstanding answers: ("ack", sysid, command) and ("param", sysid, name)."""
        self._param_types: dict[tuple[int, str], int] = {}
        """(sysid, name) -> MAV_PARAM_TYPE the vehicle reported."""
        self._rtt: dict[int, RoundTrip] = {}
        self._texts_since = texts_since
        self._heard_us = heard_us

    # ------------------------------------------------------------- answers (inbound)
    def on_command_ack(self, sysid: int, m: MAVLinkMessage) -> None:
        """A COMMAND_ACK addressed to us (or to everyone) from ``sysid``."""
        self.expectations.fulfil(("ack", sysid, m.command), m)

    def on_param_value(self, sysid: int, m: MAVLinkMessage) -> None:
        self._param_types[(sysid, m.param_id)] = m.param_type
        self.expectations.fulfil(("param", sysid, m.param_id), m)

    def round_trip(self, sysid: int) -> RoundTrip:
        """The command round trip measured on this vehicle's link."""
        rtt = self._rtt.get(sysid)
        if rtt is None:
            rtt = self._rtt[sysid] = RoundTrip()
        return rtt

    # ------------------------------------------------------------- done by state
    # Each predicate counts only what the vehicle reported after it was made (just before
    # the command's first copy went out): a HEARTBEAT from before says nothing about it.
    def _in_mode(self, sysid: int, *modes: object) -> Callable[[], bool]:
        """A HEARTBEAT since now shows one of ``modes``."""
        r, st, since = self._row(sysid), self.table.store, self.clock.now()
        # st[...] is looked up at each call: the table may grow meanwhile
        return lambda: st["last_heartbeat"][r] > since and any(st["mode"][r] is m for m in modes)

    def _armed_is(self, sysid: int, armed: bool) -> Callable[[], bool]:
        """A HEARTBEAT since now shows the vehicle armed (or disarmed)."""
        r, st, since = self._row(sysid), self.table.store, self.clock.now()
        return lambda: st["last_heartbeat"][r] > since and bool(st["armed"][r]) is armed

    def _climbing(self, sysid: int, altitude: float) -> Callable[[], bool]:
        """A position since now shows it in the air (up a metre, or half the take-off
        altitude), or armed and rising faster than 0.3 m/s. Up in the air needs no armed
        bit: over a lossy radio the HEARTBEATs saying so may all be lost while it climbs
        (seen: 7 s of them at 30 % bursty loss, the vehicle at 10 m meanwhile)."""
        r, st, since = self._row(sysid), self.table.store, self.clock.now()
        up = min(1.0, 0.5 * altitude)
        return lambda: (
            st["last_position"][r] > since
            and (
                st["alt_rel"][r] >= up
                or (bool(st["armed"][r]) and st["velocities_enu"][r, 2] > 0.3)
            )
        )

    def _row(self, sysid: int) -> int:
        row = self.table.rows.get(sysid)
        if row is None:
            raise UnknownVehicleError(sysid)
        return row

    def _route(self, sysid: int) -> Peer:
        peer = self.routes.get(sysid)
        if peer is None:
            raise UnknownVehicleError(sysid)
        return peer

    def sysids(self) -> list[int]:
        """Every vehicle heard, in id order."""
        return sorted(self.table.rows)

    # ------------------------------------------------------------- commands
    async def command_long(
        self,
        sysid: int,
        command: int,
        p1: float = 0.0,
        p2: float = 0.0,
        p3: float = 0.0,
        p4: float = 0.0,
        p5: float = 0.0,
        p6: float = 0.0,
        p7: float = 0.0,
        *,
        timeout: float | None = None,
        retries: int | None = None,
        done: Callable[[], bool] | None = None,
    ) -> MAVLinkMessage | Confirmed:
        """COMMAND_LONG with acknowledgement; returns the ACCEPTED COMMAND_ACK, or
        ``Confirmed`` when ``done()`` (the vehicle's state) shows the command took effect
        although its ACK was lost or a late copy was refused.

        Resent with backoff for up to ``command_retries`` resends and ``command_budget``
        seconds, each attempt waiting for what the vehicle's link has measured.
        Raises CommandError (carrying MAV_RESULT), CommandTimeout, UnknownVehicleError."""
        self._route(sysid)
        compid = int(self.table.compid[self.table.row_of(sysid)])

        def send(attempt: int) -> None:
            self._route(sysid).send(
                mav.MAVLink_command_long_message(
                    sysid & 0xFF, compid, command, min(attempt, 255), p1, p2, p3, p4, p5, p6, p7
                )
            )

        sent = self.clock.now()
        try:
            return await run_command(
                self.expectations,
                send,
                sysid,
                command,
                timeout=self.config.command_timeout if timeout is None else timeout,
                retries=self.config.command_retries if retries is None else retries,
                clock=self.clock,
                backoff=self.config.command_backoff,
                max_timeout=self.config.command_max_timeout,
                budget=self.config.command_budget,
                rtt=self.round_trip(sysid),
                done=done,
            )
        except CommandError as exc:
            # a refusal that has a reason: wait a moment for its words (UNSUPPORTED has none)
            exc.reason = await self._reason(sysid, sent, wait=exc.result in _RETRYABLE)
            raise

    async def _reason(self, sysid: int, since: float, *, wait: bool = True) -> str:
        """The vehicle's own words for a refusal: its STATUSTEXT since the command went out
        (ArduPilot sends it just before the ACK; a lossy link may reorder them)."""
        texts = self._texts_since(sysid, since)
        if not texts and wait and self.config.reason_grace > 0:
            await self.clock.wait_until(
                lambda: bool(self._texts_since(sysid, since)), self.config.reason_grace, 0.02
            )
            texts = self._texts_since(sysid, since)
        return "; ".join(texts)

    def autopilot(self, sysid: int) -> Autopilot:
        return Autopilot.from_heartbeat(int(self.table.autopilot[self.table.row_of(sysid)]))

    def family(self, sysid: int) -> AutopilotFamily:
        """The vehicle's autopilot family: its modes and wire conventions."""
        return family_of(self.table.autopilot[self.table.row_of(sysid)])

    async def set_mode(self, sysid: int, mode: FlightMode | ModeIntent | str) -> FlightMode:
        """Switch flight mode (MAV_CMD_DO_SET_MODE); returns the family's mode used.

        A family with a guided pre-roll (PX4 OFFBOARD) first gets a hold setpoint streamed
        for that long. Leaving for a non-guided mode stops this vehicle's setpoint keep-alive."""
        family = self.family(sysid)
        target = family.resolve(mode)
        preroll = family.is_guided(target) and family.guided_preroll_s > 0
        if not family.is_guided(target):
            self.setpoints.stop([sysid])
        elif preroll:
            await self._guided_preroll(sysid, family)
        for again in (preroll, False):
            try:
                await self.command_long(
                    sysid,
                    mav.MAV_CMD_DO_SET_MODE,
                    *family.mode_command_params(target),
                    done=self._in_mode(sysid, target),
                )
                break
            except CommandError as exc:
                # PX4 refuses OFFBOARD (TEMPORARILY_REJECTED) until it has seen the setpoints
                # come faster than 2 Hz: a lossy link may have eaten some; stream once more
                if not again or exc.result is not MavResult.TEMPORARILY_REJECTED:
                    raise
                await self._guided_preroll(sysid, family)
        return target  # type: ignore[return-value]

    async def _guided_preroll(self, sysid: int, family: AutopilotFamily) -> None:
        """Stream setpoints for the family's pre-roll before its guided mode is asked for:
        a hold at the present position unless setpoints already stream (the law's, or a
        hold just started), and in either case for the whole pre-roll, since PX4 counts
        the rate of what it has received, not what we meant to send."""
        if not self.setpoints.streaming(sysid, within=0.5):
            if math.isnan(self.table.lat[self.table.row_of(sysid)]):
                mode = family.intents[ModeIntent.GUIDED].label
                raise LinkError(f"vehicle {sysid}: no position yet to hold while entering {mode}")
            self.setpoints.hold([sysid])
        await self.clock.sleep(family.guided_preroll_s)

    async def set_takeoff_mode(self, sysid: int) -> FlightMode:
        """The mode the vehicle's family arms and takes off in (ArduPilot GUIDED; PX4 Hold,
        since NAV_TAKEOFF takes a PX4 vehicle out of OFFBOARD and its climb ends in Hold)."""
        return await self.set_mode(sysid, self.family(sysid).takeoff_intent)

    async def arm(self, sysid: int) -> MAVLinkMessage | Confirmed:
        """One arming command (MAV_CMD_COMPONENT_ARM_DISARM); see ``arm_when_ready``."""
        return await self.command_long(
            sysid, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, done=self._armed_is(sysid, True)
        )

    async def arm_when_ready(
        self,
        sysid: int,
        *,
        timeout: float | None = None,
        on_refused: Callable[[int, CommandError], None] | None = None,
    ) -> MAVLinkMessage:
        """Arm as a real vehicle allows: wait until it has heard our heartbeats (``heard_us``)
        and reports its pre-arm checks passing (where it reports them), then arm; a refusal
        that may clear (a GCS failsafe clears at the vehicle's next check after it hears us,
        an EKF settles) is retried every ``arm_retry_period`` until ``timeout``
        (``arm_timeout``). Every refusal goes to ``on_refused`` with the vehicle's reason.

        Raises the last CommandError (its ``reason`` is the vehicle's STATUSTEXT) or
        CommandTimeout. If the pre-arm checks never pass, one attempt is still made, so the
        vehicle says why."""
        cfg = self.config
        deadline = self.clock.now() + (cfg.arm_timeout if timeout is None else timeout)
        rows = self.table.rows

        def ready() -> bool:
            r = rows.get(sysid)
            return r is not None and self._heard_us(sysid) and self.table.prearm[r] != 0

        await self.clock.wait_until(ready, max(0.0, deadline - self.clock.now()))
        while True:
            try:
                return await self.arm(sysid)
            except CommandError as exc:
                if on_refused is not None:
                    on_refused(sysid, exc)
                late = self.clock.now() + cfg.arm_retry_period > deadline
                if exc.result not in _RETRYABLE or late:
                    raise
            await self.clock.sleep(cfg.arm_retry_period)

    async def disarm(self, sysid: int, *, force: bool = False) -> MAVLinkMessage | Confirmed:
        """Disarm; ``force`` disarms even in flight (ArduPilot and PX4 magic 21196)."""
        return await self.command_long(
            sysid,
            mav.MAV_CMD_COMPONENT_ARM_DISARM,
            0.0,
            FORCE_DISARM_MAGIC if force else 0.0,
            done=self._armed_is(sysid, False),
        )

    async def takeoff(self, sysid: int, altitude: float) -> MAVLinkMessage | Confirmed:
        """Take off to ``altitude`` metres above home (MAV_CMD_NAV_TAKEOFF), in the
        family's terms (ArduPilot: param7 above home; PX4: above mean sea level, so it
        needs a position first)."""
        t = self.table
        r = t.row_of(sysid)
        try:
            params = self.family(sysid).takeoff_params(altitude, t.alt_msl[r] - t.alt_rel[r])
        except TakeoffError as exc:
            raise LinkError(f"vehicle {sysid}: {exc}") from None
        return await self.command_long(
            sysid, mav.MAV_CMD_NAV_TAKEOFF, *params, done=self._climbing(sysid, altitude)
        )

    async def land(self, sysid: int) -> MAVLinkMessage | FlightMode:
        """Land here (MAV_CMD_NAV_LAND; the LAND mode where the command is unsupported)."""
        self.setpoints.stop([sysid])
        try:
            land = self.family(sysid).intents[ModeIntent.LAND]
            return await self.command_long(
                sysid, mav.MAV_CMD_NAV_LAND, 0, 0, 0, _NAN, 0, 0, 0, done=self._in_mode(sysid, land)
            )
        except CommandError as exc:
            if exc.result is not MavResult.UNSUPPORTED:
                raise
        return await self.set_mode(sysid, ModeIntent.LAND)

    async def rtl(self, sysid: int) -> MAVLinkMessage | FlightMode:
        """Return to launch (MAV_CMD_NAV_RETURN_TO_LAUNCH; the RTL mode where unsupported)."""
        self.setpoints.stop([sysid])
        try:
            rtl = self.family(sysid).intents[ModeIntent.RTL]
            return await self.command_long(
                sysid, mav.MAV_CMD_NAV_RETURN_TO_LAUNCH, done=self._in_mode(sysid, rtl)
            )
        except CommandError as exc:
            if exc.result is not MavResult.UNSUPPORTED:
                raise
        return await self.set_mode(sysid, ModeIntent.RTL)

    async def set_message_interval(
        self, sysid: int, message: str | int, rate_hz: float | None
    ) -> MAVLinkMessage:
        """MAV_CMD_SET_MESSAGE_INTERVAL: ``rate_hz`` > 0 streams at that rate, 0 stops the
        message, None restores the autopilot's default."""
        msgid = message if isinstance(message, int) else _message_id(message)
        if rate_hz is None:
            interval = 0.0
        elif rate_hz <= 0:
            interval = -1.0
        else:
            interval = 1e6 / rate_hz
        return await self.command_long(sysid, mav.MAV_CMD_SET_MESSAGE_INTERVAL, msgid, interval)

    def request_data_stream(self, sysid: int, stream_id: int, rate_hz: float) -> None:
        """REQUEST_DATA_STREAM (the older way; no acknowledgement exists)."""
        compid = int(self.table.compid[self.table.row_of(sysid)])
        rate = max(0, min(0xFFFF, round(rate_hz)))
        self._route(sysid).send(
            mav.MAVLink_request_data_stream_message(
                sysid & 0xFF, compid, stream_id, rate, 1 if rate else 0
            )
        )

    def _bytewise(self, sysid: int) -> bool:
        return self.family(sysid).bytewise_params

    async def _param_exchange(
        self,
        sysid: int,
        name: str,
        make: Callable[[int], Any],
        settled: Callable[[int, Any], bool] | None = None,
    ) -> Any:
        """Send ``make(attempt)`` until a PARAM_VALUE for ``name`` answers it, with the same
        backoff and budget as commands; ``settled(attempt, msg)`` (default: any answer)
        says whether that answer ends the exchange."""
        cfg = self.config
        key = ("param", sysid, name)
        rtt = self.round_trip(sysid)
        wait = rtt.timeout(
            cfg.command_timeout, min(cfg.command_timeout, MIN_WAIT_S), cfg.command_max_timeout
        )
        start = self.clock.now()
        end = start + cfg.command_budget
        attempt = 0
        async with self.expectations.lock(key):
            while attempt <= cfg.command_retries and self.clock.now() < end:
                fut = self.expectations.expect(key)
                try:
                    self._route(sysid).send(make(attempt))
                    if await self.clock.wait({fut}, min(wait, end - self.clock.now())):
                        msg = fut.result()
                        if settled is None or settled(attempt, msg):
                            return msg
                finally:
                    self.expectations.discard(key, fut)
                attempt += 1
                wait = min(cfg.command_max_timeout, wait * cfg.command_backoff)
        took = self.clock.now() - start
        raise ParamError(sysid, name, f"no PARAM_VALUE after {attempt} attempt(s) in {took:.3g} s")

    async def get_param(self, sysid: int, name: str) -> float | int:
        """Read one parameter (PARAM_REQUEST_READ -> PARAM_VALUE)."""
        compid = int(self.table.compid[self.table.row_of(sysid)])
        msg = await self._param_exchange(
            sysid,
            name,
            lambda _attempt: mav.MAVLink_param_request_read_message(
                sysid & 0xFF, compid, name.encode(), -1
            ),
        )
        return decode_param_value(msg.param_value, msg.param_type, bytewise=self._bytewise(sysid))

    async def get_param_any(self, sysid: int, names: Sequence[str]) -> tuple[str, float | int]:
        """Read a parameter that has several spellings (ArduPilot 4.7 renamed SYSID_MYGCS to
        MAV_GCS_SYSID): all are asked at once, the first answer wins. Returns (name, value);
        raises ParamError when none answers. An autopilot stays silent for a name it does
        not have, so asking in turn would cost a whole timeout per missing spelling."""
        tasks = {asyncio.ensure_future(self.get_param(sysid, n)): n for n in names}
        try:
            pending = set(tasks)
            while pending:
                done, pending = await asyncio.wait(pending, return_when=asyncio.FIRST_COMPLETED)
                for task in done:
                    if task.exception() is None:
                        return tasks[task], task.result()
        finally:
            for task in tasks:
                task.cancel()
        raise ParamError(sysid, " / ".join(names), "no answer for any spelling")

    async def set_param(
        self, sysid: int, name: str, value: float, param_type: int | None = None
    ) -> float | int:
        """Write one parameter and check the vehicle's echo; returns the value it holds.

        The type is the one the vehicle reported (read first when unknown). Raises
        ParamError when no echo comes or the vehicle kept another value."""
        if param_type is None:
            param_type = self._param_types.get((sysid, name))
            if param_type is None:
                await self.get_param(sysid, name)
                param_type = self._param_types[(sysid, name)]
        bytewise = self._bytewise(sysid)
        wire = encode_param_value(value, param_type, bytewise=bytewise)
        want = decode_param_value(wire, param_type, bytewise=bytewise)
        compid = int(self.table.compid[self.table.row_of(sysid)])
        target, pname = sysid & 0xFF, name.encode()

        def make(attempt: int) -> Any:
            # PARAM_SET, then a re-read and PARAM_SET in turn: the set's echo may be lost
            # while the value took; a read answers with what the vehicle holds
            if attempt % 2:
                return mav.MAVLink_param_request_read_message(target, compid, pname, -1)
            return mav.MAVLink_param_set_message(target, compid, pname, wire, param_type)

        def holds(msg: Any) -> bool:
            got = decode_param_value(msg.param_value, msg.param_type, bytewise=bytewise)
            if isinstance(want, int) or isinstance(got, int):
                return int(got) == int(want)
            return math.isclose(got, want, rel_tol=1e-6, abs_tol=1e-9)

        # a read showing the old value means the set was lost: set again; the echo of a
        # set showing another value is the vehicle's refusal
        msg = await self._param_exchange(
            sysid, name, make, lambda attempt, m: holds(m) or attempt % 2 == 0
        )
        got = decode_param_value(msg.param_value, msg.param_type, bytewise=bytewise)
        if not holds(msg):
            raise ParamError(sysid, name, f"vehicle kept {got!r}, not {value!r}")
        return got


def _message_id(name: str) -> int:
    try:
        return int(getattr(mav, f"MAVLINK_MSG_ID_{name.upper()}"))
    except AttributeError:
        raise ValueError(f"no MAVLink message named {name!r}") from None
