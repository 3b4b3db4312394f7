"""A small fake MAVLink vehicle for the link-layer tests, over real UDP (or TCP) sockets.

It behaves like ArduPilot Copter (or, with ``autopilot="px4"``, like PX4) as far as the
ground station can tell: HEARTBEAT at 1 Hz from component 1; streams only what it is asked
for (SET_MESSAGE_INTERVAL, or REQUEST_DATA_STREAM); DO_SET_MODE, ARM_DISARM, NAV_TAKEOFF,
NAV_LAND, NAV_RETURN_TO_LAUNCH answered with COMMAND_ACK; PARAM_REQUEST_READ / PARAM_SET
answered with PARAM_VALUE; SET_POSITION_TARGET_GLOBAL_INT recorded and followed in GUIDED
(OFFBOARD). Its kinematics are a point that moves toward its target at a bounded speed;
its truth is ``lat``, ``lon``, ``alt_rel``.

It is written against pymavlink directly (not swarmgcs's codec), so the tests check the
ground station against an independent implementation of the wire.

Vehicle i listens on its own port and answers whoever sent to it last (like ArduPilot's
udpin), or with ``connect(host, port)`` it sends to one shared ground-station port.
``FakeFleet`` runs many of them on one asyncio task; ``FleetThread`` runs a fleet in a
thread of its own, for code under test that runs its own event loop (the CLI).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import threading
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

EARTH_R = 6_378_137.0
HOME = (47.397742, 8.545594, 488.0)  # lat, lon, alt AMSL (the PX4 SITL default place)

COPTER_MODES = {0, 2, 3, 4, 5, 6, 9, 16, 17}
COPTER_GUIDED, COPTER_LOITER, COPTER_RTL, COPTER_LAND, COPTER_BRAKE = 4, 5, 6, 9, 17
PX4_OFFBOARD = (6, 0)
PX4_LOITER, PX4_RTL, PX4_LAND, PX4_TAKEOFF = (4, 3), (4, 5), (4, 6), (4, 2)
PX4_POSCTL = (3, 0)

# REQUEST_DATA_STREAM group -> messages, as ArduPilot groups them
STREAM_GROUPS = {
    mav.MAV_DATA_STREAM_POSITION: [mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT],
    mav.MAV_DATA_STREAM_EXTENDED_STATUS: [
        mav.MAVLINK_MSG_ID_SYS_STATUS,
        mav.MAVLINK_MSG_ID_GPS_RAW_INT,
        mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    ],
}


def px4_custom(main: int, sub: int) -> int:
    return (main << 16) | (sub << 24)


@dataclass
class Setpoint:
    time: float
    frame: int
    type_mask: int
    lat_int: int
    lon_int: int
    alt: float
    vx: float
    vy: float
    vz: float
    target_system: int
    target_component: int


class _Proto(asyncio.DatagramProtocol):
    def __init__(self, vehicle: FakeVehicle) -> None:
        self.vehicle = vehicle

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.vehicle._received(data, addr)

    def error_received(self, exc: Exception) -> None:
        pass


class FakeVehicle:
    """One fake vehicle. Configure refusals with ``refuse[cmd] = MAV_RESULT`` and
    silence with ``ignore.add(cmd)``; ``pause()`` makes it silent as a dead process."""

    def __init__(
        self,
        sysid: int,
        *,
        autopilot: str = "ardupilot",
        home: tuple[float, float, float] = HOME,
        offset_m: tuple[float, float] = (0.0, 0.0),
        speed: float = 8.0,
        climb_rate: float = 8.0,
        supports_message_interval: bool = True,
        gps_fix: int = 3,
        satellites: int = 14,
    ) -> None:
        self.sysid = sysid
        self.px4 = autopilot == "px4"
        self.mav = mav.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.parser = mav.MAVLink(None)
        self.parser.robust_parsing = True
        self.home = home
        self.x, self.y = offset_m  # east, north of home (m)
        self.z = 0.0  # above home (m)
        self.vx = self.vy = self.vz = 0.0  # east, north, up (m/s)
        self.heading = 90.0
        self.target: tuple[float, float, float] | None = None
        self.speed = speed
        self.climb_rate = climb_rate
        self.supports_message_interval = supports_message_interval
        self.gps_fix = gps_fix
        self.satellites = satellites
        self.battery_v = 16.2
        self.armed = False
        self.custom_mode = px4_custom(*PX4_POSCTL) if self.px4 else 0
        self.intervals: dict[int, float] = {}  # msgid -> seconds
        self._due: dict[int, float] = {}
        self.heartbeat_period = 1.0
        self._next_hb = 0.0
        self.refuse: dict[int, int] = {}
        self.ignore: set[int] = set()
        self.drop_acks: dict[int, int] = {}
        """Command -> how many of its next ACKs are lost (the command itself still runs)."""
        self.commands: Counter[int] = Counter()
        self.command_log: list[tuple[int, int, tuple[float, ...]]] = []  # cmd, confirmation, p
        self.setpoints: list[Setpoint] = []
        self.gcs_heartbeats = 0
        self.gcs_seq_gaps = 0
        self._gcs_last_seq: int | None = None
        self.data_stream_requests: list[tuple[int, int]] = []
        self.params: dict[str, tuple[float, int]] = {
            "SYSID_THISMAV": (float(sysid), mav.MAV_PARAM_TYPE_UINT8),
            "SYSID_MYGCS": (255.0, mav.MAV_PARAM_TYPE_UINT8),
            "WPNAV_SPEED": (500.0, mav.MAV_PARAM_TYPE_REAL32),
            "FENCE_ENABLE": (0.0, mav.MAV_PARAM_TYPE_INT8),
        }
        self.read_only_params: set[str] = {"SYSID_THISMAV"}
        self.paused = False
        self.transport: asyncio.DatagramTransport | None = None
        self.peer: Any = None
        self.fixed_peer: Any = None
        self.port = 0
        self.tcp_writers: list[asyncio.StreamWriter] = []
        self.sent = Counter()

    # ---------------------------------------------------------------- truth
    @property
    def lat(self) -> float:
        return self.home[0] + math.degrees(self.y / EARTH_R)

    @property
    def lon(self) -> float:
        r_lat = EARTH_R * math.cos(math.radians(self.home[0]))
        return self.home[1] + math.degrees(self.x / r_lat)

    @property
    def alt_rel(self) -> float:
        return self.z

    @property
    def in_air(self) -> bool:
        return self.z > 0.05

    def mode_pair(self) -> tuple[int, int]:
        return ((self.custom_mode >> 16) & 0xFF, (self.custom_mode >> 24) & 0xFF)

    def in_guided(self) -> bool:
        if self.px4:
            return self.mode_pair() == PX4_OFFBOARD
        return self.custom_mode == COPTER_GUIDED

    def _xy_of(self, lat: float, lon: float) -> tuple[float, float]:
        y = math.radians(lat - self.home[0]) * EARTH_R
        x = math.radians(lon - self.home[1]) * EARTH_R * math.cos(math.radians(self.home[0]))
        return x, y

    # ---------------------------------------------------------------- sockets
    async def serve(self, port: int = 0, host: str = "127.0.0.1") -> int:
        """Listen on a UDP port (0: any free one); answer whoever sent last."""
        loop = asyncio.get_running_loop()
        self.transport, _ = await loop.create_datagram_endpoint(
            lambda: _Proto(self), local_addr=(host, port)
        )
        self.port = self.transport.get_extra_info("sockname")[1]
        return self.port

    async def connect(self, host: str, port: int) -> None:
        """Send to one ground-station port (shared-port setups) from a socket of our own."""
        loop = asyncio.get_running_loop()
        self.transport, _ = await loop.create_datagram_endpoint(
            lambda: _Proto(self), local_addr=("127.0.0.1", 0)
        )
        self.fixed_peer = (host, port)
        self.port = self.transport.get_extra_info("sockname")[1]

    async def serve_tcp(self, port: int = 0) -> asyncio.Server:
        """Listen on TCP like ArduPilot's SITL (5760 + 10*I); frames go to every client."""

        async def client(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            self.tcp_writers.append(writer)
            try:
                while data := await reader.read(4096):
                    self._received(data, None)
            finally:
                self.tcp_writers.remove(writer)
                writer.close()

        server = await asyncio.start_server(client, "127.0.0.1", port)
        self.port = server.sockets[0].getsockname()[1]
        return server

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()
            self.transport = None

    def pause(self) -> None:
        self.paused = True

    def resume(self) -> None:
        self.paused = False

    def send(self, msg: Any) -> None:
        if self.paused:
            return
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.sent[msg.get_type()] += 1
        for w in self.tcp_writers:
            w.write(buf)
        if self.transport is None:
            return
        dest = self.fixed_peer or self.peer
        if dest is not None:
            self.transport.sendto(buf, dest)

    def _received(self, data: bytes, addr: Any) -> None:
        if self.paused:
            return
        if addr is not None and self.fixed_peer is None:
            self.peer = addr
        try:
            msgs = self.parser.parse_buffer(data) or []
        except mav.MAVError:
            return
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                continue
            self._handle(m)

    # ---------------------------------------------------------------- inbound
    def _ack(self, command: int, result: int, target: int) -> None:
        self.send(mav.MAVLink_command_ack_message(command, result, 0, 0, target, 190))

    def _handle(self, m: Any) -> None:
        t = m.get_type()
        if t == "HEARTBEAT":
            self.gcs_heartbeats += 1
        seq = m.get_seq()
        if self._gcs_last_seq is not None:
            self.gcs_seq_gaps += (seq - self._gcs_last_seq - 1) % 256
        self._gcs_last_seq = seq
        if getattr(m, "target_system", self.sysid) not in (0, self.sysid):
            return
        if t == "COMMAND_LONG":
            self._command(m)
        elif t == "SET_POSITION_TARGET_GLOBAL_INT":
            self.setpoints.append(
                Setpoint(
                    time.monotonic(), m.coordinate_frame, m.type_mask, m.lat_int, m.lon_int,
                    m.alt, m.vx, m.vy, m.vz, m.target_system, m.target_component,
                )
            )  # fmt: skip
            if self.in_guided() and self.in_air:
                x, y = self._xy_of(m.lat_int * 1e-7, m.lon_int * 1e-7)
                self.target = (x, y, m.alt)
        elif t == "REQUEST_DATA_STREAM":
            self.data_stream_requests.append((m.req_stream_id, m.req_message_rate))
            for msgid in STREAM_GROUPS.get(m.req_stream_id, []):
                if m.start_stop and m.req_message_rate > 0:
                    self.intervals[msgid] = 1.0 / m.req_message_rate
                else:
                    self.intervals.pop(msgid, None)
        elif t == "PARAM_REQUEST_READ":
            name = m.param_id
            if name in self.params:
                self._param_value(name)
        elif t == "PARAM_SET":
            name = m.param_id
            if name in self.params:
                if name not in self.read_only_params:
                    self.params[name] = (float(m.param_value), self.params[name][1])
                self._param_value(name)

    def _param_value(self, name: str) -> None:
        value, ptype = self.params[name]
        names = sorted(self.params)
        self.send(
            mav.MAVLink_param_value_message(
                name.encode(), value, ptype, len(names), names.index(name)
            )
        )

    def _command(self, m: Any) -> None:
        cmd = m.command
        p = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
        self.commands[cmd] += 1
        self.command_log.append((cmd, m.confirmation, p))
        if cmd in self.ignore:
            return
        if cmd in self.refuse:
            self._ack(cmd, self.refuse[cmd], m.get_srcSystem())
            return
        result = self._execute(cmd, p)
        if self.drop_acks.get(cmd, 0) > 0:
            self.drop_acks[cmd] -= 1
            return
        self._ack(cmd, result, m.get_srcSystem())

    def _execute(self, cmd: int, p: tuple[float, ...]) -> int:
        R = mav
        if cmd == R.MAV_CMD_SET_MESSAGE_INTERVAL:
            if not self.supports_message_interval:
                return R.MAV_RESULT_UNSUPPORTED
            msgid, interval = int(p[0]), p[1]
            if interval < 0:
                self.intervals.pop(msgid, None)
            elif interval > 0:
                self.intervals[msgid] = interval * 1e-6
            return R.MAV_RESULT_ACCEPTED
        if cmd == R.MAV_CMD_DO_SET_MODE:
            if not int(p[0]) & R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return R.MAV_RESULT_UNSUPPORTED
            if self.px4:
                pair = (int(p[1]), int(p[2]))
                if pair == PX4_OFFBOARD and not self._offboard_stream_ok():
                    return R.MAV_RESULT_TEMPORARILY_REJECTED
                self.custom_mode = px4_custom(*pair)
            else:
                if int(p[1]) not in COPTER_MODES:
                    return R.MAV_RESULT_FAILED
                self.custom_mode = int(p[1])
            self._mode_changed()
            return R.MAV_RESULT_ACCEPTED
        if cmd == R.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1.0:
                if self.gps_fix < 3:
                    return R.MAV_RESULT_FAILED
                self.armed = True
                return R.MAV_RESULT_ACCEPTED
            if self.in_air and p[1] != 21196.0:
                return R.MAV_RESULT_FAILED
            self.armed = False
            return R.MAV_RESULT_ACCEPTED
        if cmd == R.MAV_CMD_NAV_TAKEOFF:
            if not self.armed or self.target is not None:  # ArduCopter: FAILED when flying
                return R.MAV_RESULT_FAILED
            if self.px4:
                alt = p[6] - self.home[2]
                self.custom_mode = px4_custom(*PX4_TAKEOFF)
            else:
                if self.custom_mode != COPTER_GUIDED:
                    return R.MAV_RESULT_FAILED
                alt = p[6]
            self.target = (self.x, self.y, alt)
            return R.MAV_RESULT_ACCEPTED
        if cmd == R.MAV_CMD_NAV_LAND:
            self.custom_mode = px4_custom(*PX4_LAND) if self.px4 else COPTER_LAND
            self._mode_changed()
            return R.MAV_RESULT_ACCEPTED
        if cmd == R.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            self.custom_mode = px4_custom(*PX4_RTL) if self.px4 else COPTER_RTL
            self._mode_changed()
            return R.MAV_RESULT_ACCEPTED
        return R.MAV_RESULT_UNSUPPORTED

    def _offboard_stream_ok(self) -> bool:
        now = time.monotonic()
        recent = [s for s in self.setpoints if now - s.time < 1.0]
        return len(recent) > 2 and now - recent[-1].time < 0.5

    def _mode_changed(self) -> None:
        land = px4_custom(*PX4_LAND) if self.px4 else COPTER_LAND
        rtl = px4_custom(*PX4_RTL) if self.px4 else COPTER_RTL
        brake = COPTER_BRAKE if not self.px4 else px4_custom(*PX4_LOITER)
        if self.custom_mode == land:
            self.target = (self.x, self.y, 0.0)
        elif self.custom_mode == rtl:
            self.target = (0.0, 0.0, max(self.z, 15.0))
        elif self.custom_mode == brake:
            self.target = (self.x, self.y, self.z)

    # ---------------------------------------------------------------- simulation
    def step(self, now: float, dt: float) -> None:
        if self.target is not None and self.armed:
            tx, ty, tz = self.target
            dx, dy, dz = tx - self.x, ty - self.y, tz - self.z
            d = math.hypot(dx, dy)
            s = min(self.speed * dt, d)
            self.vx, self.vy = ((dx / d) * s / dt, (dy / d) * s / dt) if d > 1e-9 else (0.0, 0.0)
            self.x += self.vx * dt
            self.y += self.vy * dt
            c = max(-self.climb_rate * dt, min(self.climb_rate * dt, dz))
            self.vz = c / dt
            self.z += c
            if self.z <= 0.0 and tz <= 0.0:
                self.z = 0.0
                self.vz = 0.0
                self.armed = False  # auto-disarm on landing, as ArduPilot does
                self.target = None
            rtl = px4_custom(*PX4_RTL) if self.px4 else COPTER_RTL
            if self.custom_mode == rtl and math.hypot(self.x, self.y) < 0.1:
                self.target = (0.0, 0.0, 0.0)
        else:
            self.vx = self.vy = self.vz = 0.0
        if now >= self._next_hb:
            self._next_hb = now + self.heartbeat_period
            self._send_heartbeat()
        for msgid, interval in list(self.intervals.items()):
            due = self._due.get(msgid, 0.0)
            if now >= due:
                self._due[msgid] = max(due + interval, now)
                self._send_stream(msgid, now)

    def _send_heartbeat(self) -> None:
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
            mav.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0
        )
        state = mav.MAV_STATE_ACTIVE if self.armed else mav.MAV_STATE_STANDBY
        ap = mav.MAV_AUTOPILOT_PX4 if self.px4 else mav.MAV_AUTOPILOT_ARDUPILOTMEGA
        self.send(
            mav.MAVLink_heartbeat_message(
                mav.MAV_TYPE_QUADROTOR, ap, base, self.custom_mode, state, 3
            )
        )

    def _send_stream(self, msgid: int, now: float) -> None:
        boot_ms = int(now * 1000) & 0xFFFFFFFF
        if msgid == mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            self.send(
                mav.MAVLink_global_position_int_message(
                    boot_ms, round(self.lat * 1e7), round(self.lon * 1e7),
                    round((self.home[2] + self.z) * 1000), round(self.z * 1000),
                    round(self.vy * 100), round(self.vx * 100), round(-self.vz * 100),
                    round(self.heading * 100) % 36000,
                )
            )  # fmt: skip
        elif msgid == mav.MAVLINK_MSG_ID_SYS_STATUS:
            self.send(
                mav.MAVLink_sys_status_message(
                    0, 0, 0, 200, round(self.battery_v * 1000), 1200, 87, 0, 0, 0, 0, 0, 0
                )
            )
        elif msgid == mav.MAVLINK_MSG_ID_GPS_RAW_INT:
            self.send(
                mav.MAVLink_gps_raw_int_message(
                    boot_ms * 1000, self.gps_fix, round(self.lat * 1e7), round(self.lon * 1e7),
                    round((self.home[2] + self.z) * 1000), 80, 120, 0, 65535, self.satellites,
                )
            )  # fmt: skip
        elif msgid == mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            landed = mav.MAV_LANDED_STATE_IN_AIR if self.in_air else mav.MAV_LANDED_STATE_ON_GROUND
            self.send(mav.MAVLink_extended_sys_state_message(0, landed))


@dataclass
class FakeFleet:
    """Many fake vehicles stepped by one task at ``rate`` Hz."""

    vehicles: list[FakeVehicle] = field(default_factory=list)
    rate: float = 100.0
    _task: asyncio.Task[None] | None = None
    _servers: list[asyncio.Server] = field(default_factory=list)

    @classmethod
    def make(cls, n: int, first_sysid: int = 1, spacing_m: float = 6.0, **kw: Any) -> FakeFleet:
        cols = max(1, math.ceil(math.sqrt(n)))
        vs = [
            FakeVehicle(
                first_sysid + i, offset_m=(spacing_m * (i % cols), spacing_m * (i // cols)), **kw
            )
            for i in range(n)
        ]
        return cls(vs)

    def by_sysid(self, sysid: int) -> FakeVehicle:
        return next(v for v in self.vehicles if v.sysid == sysid)

    async def serve_each(self, ports: list[int] | None = None) -> list[int]:
        """Each vehicle on its own UDP port; returns the ports."""
        ports = ports or [0] * len(self.vehicles)
        return [await v.serve(p) for v, p in zip(self.vehicles, ports, strict=True)]

    async def connect_all(self, host: str, port: int) -> None:
        for v in self.vehicles:
            await v.connect(host, port)

    async def serve_tcp_each(self) -> list[int]:
        out = []
        for v in self.vehicles:
            self._servers.append(await v.serve_tcp())
            out.append(v.port)
        return out

    async def _run(self) -> None:
        dt = 1.0 / self.rate
        last = time.monotonic()
        while True:
            await asyncio.sleep(dt)
            now = time.monotonic()
            step = max(1e-4, min(now - last, 0.1))
            last = now
            for v in self.vehicles:
                v.step(now, step)

    async def __aenter__(self) -> FakeFleet:
        self._task = asyncio.get_running_loop().create_task(self._run())
        return self

    async def __aexit__(self, *exc: object) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        for v in self.vehicles:
            v.close()
        for s in self._servers:
            s.close()


def free_port_block(n: int, *, start: int = 20000, stop: int = 32000) -> list[int]:
    """n consecutive free UDP ports on 127.0.0.1 (bound then released; tests rebind them),
    below the kernel's ephemeral range so that no test's own socket takes them meanwhile."""
    from swarmgcs.link.ports import free_udp_block

    base = free_udp_block(n, low=start, high=stop)
    return list(range(base, base + n))


class FleetThread:
    """A FakeFleet in its own thread and event loop (for code that calls asyncio.run)."""

    def __init__(self, fleet: FakeFleet, ports: list[int]) -> None:
        self.fleet = fleet
        self.ports = ports
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=self._main, daemon=True)
        self.error: BaseException | None = None

    def _main(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._body())
        except BaseException as exc:  # reported to the test
            self.error = exc
            self._ready.set()

    async def _body(self) -> None:
        self._stop = asyncio.Event()
        await self.fleet.serve_each(self.ports)
        async with self.fleet:
            self._ready.set()
            await self._stop.wait()

    def __enter__(self) -> FleetThread:
        self._thread.start()
        self._ready.wait(10)
        if self.error is not None:
            raise self.error
        return self

    def __exit__(self, *exc: object) -> None:
        if self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(10)
        self._loop.close()


def counts_by_type(vehicles: list[FakeVehicle]) -> dict[str, int]:
    total: defaultdict[str, int] = defaultdict(int)
    for v in vehicles:
        for k, n in v.sent.items():
            total[k] += n
    return dict(total)
