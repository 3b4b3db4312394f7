"""The vehicle state table: one row per vehicle, every column a numpy array, and the
decoders that fill it from telemetry.

Every column is declared once, as a ``Column`` attribute of ``VehicleTable`` (dtype, fill
value, unit, frame and meaning); reading one (``table.lat``, ``table.armed``) gives a
read-only view of the used rows, typed and documented. The decoders below (one function
per message, ``DECODERS``) are the only writers of telemetry: they store scalars into
``table.store[name]``, the full-capacity arrays, with no allocation. Adding a telemetry
field is one ``Column`` line and one line in its message's decoder, here.

A vehicle gets its row when its first heartbeat is heard and keeps it for the table's
life; rows are never reused, so a row index is a stable handle. The arrays grow by
doubling; a view taken before the table grew keeps the old storage: take it again after
growth.

NaN means "not heard yet". Times are seconds of the ground station's mission clock.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Generic, TypeVar, overload

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import ardupilotmega as mav

from swarmgcs.geo import MissionFrame

from .modes import Autopilot, FlightMode, decode_mode

__all__ = [
    "DECODERS",
    "TRACKED_MESSAGES",
    "Column",
    "PositionGate",
    "VehicleState",
    "VehicleTable",
]

TRACKED_MESSAGES: tuple[str, ...] = (
    "HEARTBEAT",
    "GLOBAL_POSITION_INT",
    "SYS_STATUS",
    "GPS_RAW_INT",
    "EXTENDED_SYS_STATE",
    "ATTITUDE",
    "COMMAND_ACK",
)
"""Messages whose per-vehicle rate the table keeps (columns of ``rates``)."""

D = TypeVar("D", bound=np.generic)
_NAN = math.nan
_UINT16_MAX = 0xFFFF
_ARMED = mav.MAV_MODE_FLAG_SAFETY_ARMED
_PREARM = mav.MAV_SYS_STATUS_PREARM_CHECK


@dataclass(frozen=True)
class PositionGate:
    """What a believable position report is. A report that moved further than the airframe
    can fly since the last believed one (plus the GPS error), an altitude step of the same
    kind, 0/0, or a place ``far_m`` from the mission origin is not believed: the position
    held stays the last good one and the vehicle is marked degraded, as is a GPS fix below
    3D. It is believed again after its reports have been plausible for ``rejoin_s``."""

    max_speed: float = 20.0
    """m/s: the fastest the airframe flies (horizontally)."""
    max_climb: float = 10.0
    """m/s: the fastest it climbs or sinks."""
    error_m: float = 5.0
    """m: GPS error allowed on top of the motion."""
    max_gap_s: float = 2.0
    """s: a longer silence does not widen what is plausible (a held vehicle stays put)."""
    rejoin_s: float = 3.0
    """s: plausible reports for this long end the degraded state."""
    far_m: float = 5000.0
    """m from the mission origin: a report further away is not believed."""
    min_fix: int = 3
    """GPS_RAW_INT.fix_type below this (3: 3D) degrades the vehicle."""

    def plausible(self, d_horizontal: float, d_vertical: float, dt: float) -> bool:
        dt = min(max(dt, 0.0), self.max_gap_s)
        return (
            d_horizontal <= self.max_speed * dt + self.error_m
            and d_vertical <= self.max_climb * dt + self.error_m
        )


_M_PER_DEG = 111_319.49
"""m per degree of latitude (and of longitude at the equator): enough to judge a jump."""


class Column(Generic[D]):
    """One declared column of the vehicle table. On a table it reads as a read-only view
    of the used rows, shape (n, *shape); on the class it is this declaration."""

    def __init__(
        self,
        dtype: type[D],
        fill: Any,
        doc: str,
        *,
        unit: str = "",
        frame: str = "",
        shape: tuple[int, ...] = (),
    ) -> None:
        self.dtype = np.dtype(dtype)
        self.fill = fill
        self.unit = unit
        self.frame = frame
        self.shape = shape
        self.name = ""
        where = ", ".join(x for x in (unit, frame) if x)
        self.__doc__ = f"{doc} [{where}]" if where else doc

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def allocate(self, capacity: int) -> np.ndarray:
        return np.full((capacity, *self.shape), self.fill, dtype=self.dtype)

    @overload
    def __get__(self, table: None, owner: type | None = None) -> Column[D]: ...
    @overload
    def __get__(self, table: VehicleTable, owner: type | None = None) -> NDArray[D]: ...
    def __get__(self, table, owner=None):
        if table is None:
            return self
        view = table.store[self.name][: table._n]
        view.flags.writeable = False
        return view


@dataclass(frozen=True, slots=True)
class VehicleState:
    """One row of the table, copied out (for printing, logging, tests)."""

    sysid: int
    """The vehicle id: its MAVLink system id on network 0, network * 256 + system id else."""
    network: int
    system_id: int
    """The MAVLink system id on the wire."""
    autopilot: Autopilot
    mode: FlightMode | None
    armed: bool
    lat: float
    lon: float
    alt_rel: float
    alt_msl: float
    position_enu: tuple[float, float, float]
    velocity_enu: tuple[float, float, float]
    heading: float
    gps_fix: int
    satellites: int
    battery_voltage: float
    battery_remaining: float
    system_status: int
    landed_state: int
    last_heard: float
    lost: bool
    packet_loss: float
    rates: dict[str, float]
    signing_rejected: int = 0
    """Frames with its system id dropped by the signing check (an attacker, or no key)."""

    @property
    def mode_label(self) -> str:
        return self.mode.label if self.mode is not None else "?"


class VehicleTable:
    """Array-backed state of every vehicle the ground station has heard."""

    # ------------------------------------------------------------- identity
    sysids = Column(np.int32, 0, "The vehicle id: network * 256 + MAVLink system id")
    system_id = Column(np.int32, 0, "MAVLink system id on the wire")
    network = Column(np.int32, 0, "The network (system id space) the vehicle is on")
    compid = Column(np.int32, 0, "Component id the vehicle's autopilot speaks from")
    # ------------------------------------------------------------- HEARTBEAT
    autopilot = Column(np.int32, int(Autopilot.INVALID), "HEARTBEAT.autopilot (MAV_AUTOPILOT)")
    mav_type = Column(np.int32, 0, "HEARTBEAT.type (MAV_TYPE)")
    base_mode = Column(np.int32, 0, "HEARTBEAT.base_mode (MAV_MODE_FLAG bits)")
    custom_mode = Column(np.int64, -1, "HEARTBEAT.custom_mode (-1: not heard)")
    system_status = Column(np.int32, 0, "HEARTBEAT.system_status (MAV_STATE)")
    armed = Column(np.bool_, False, "Motors armed (HEARTBEAT.base_mode SAFETY_ARMED)")
    mode = Column(np.object_, None, "Flight mode of the vehicle's family; None: unknown")
    last_heartbeat = Column(np.float64, _NAN, "When the last HEARTBEAT came", unit="s")
    # ------------------------------------------------------------- GLOBAL_POSITION_INT
    lat = Column(np.float64, _NAN, "Latitude", unit="deg", frame="WGS84")
    lon = Column(np.float64, _NAN, "Longitude", unit="deg", frame="WGS84")
    alt_msl = Column(np.float64, _NAN, "Altitude above mean sea level", unit="m")
    alt_rel = Column(np.float64, _NAN, "Altitude above home", unit="m")
    velocities_enu = Column(
        np.float64, _NAN, "Velocity east, north, up", unit="m/s", frame="ENU", shape=(3,)
    )
    heading = Column(np.float64, _NAN, "Heading, clockwise from north", unit="deg")
    last_position = Column(np.float64, _NAN, "When the last position came", unit="s")
    # ------------------------------------------------------------- GPS, SYS_STATUS, ...
    gps_fix = Column(np.int32, 0, "GPS_RAW_INT.fix_type (MAV_GPS_FIX_TYPE)")
    satellites = Column(np.int32, -1, "Satellites visible (-1: unknown)")
    battery_voltage = Column(np.float64, _NAN, "Battery voltage", unit="V")
    battery_remaining = Column(np.float64, _NAN, "Battery remaining", unit="%")
    prearm = Column(np.int8, -1, "SYS_STATUS pre-arm check: 1 passing, 0 failing, -1 unknown")
    landed_state = Column(
        np.int32, mav.MAV_LANDED_STATE_UNDEFINED, "EXTENDED_SYS_STATE (MAV_LANDED_STATE)"
    )
    # ------------------------------------------------------------- link bookkeeping
    first_heard = Column(np.float64, _NAN, "When the vehicle was first heard", unit="s")
    last_heard = Column(np.float64, _NAN, "When any message of it last came", unit="s")
    lost = Column(np.bool_, False, "Silent for longer than the lost timeout")
    # ------------------------------------------------------------- plausibility (PositionGate)
    degraded = Column(np.bool_, False, "Its position is not believed (a glitch, no 3D fix)")
    degraded_reason = Column(np.object_, "", "Why the position is not believed")
    consistent_since = Column(
        np.float64, _NAN, "While degraded: since when its reports are plausible again", unit="s"
    )
    position_rejects = Column(np.int64, 0, "Position reports not believed")
    position_boot_ms = Column(
        np.int64, -1, "GLOBAL_POSITION_INT.time_boot_ms of the position held", unit="ms"
    )
    stale_positions = Column(np.int64, 0, "Position reports older than the one held (reordered)")
    streams_requested = Column(np.bool_, False, "Its telemetry streams have been asked for")
    packets_received = Column(np.int64, 0, "Frames received (from sequence numbers)")
    packets_lost = Column(np.int64, 0, "Frames lost (sequence gaps)")
    signing_rejected = Column(
        np.int64, 0, "Frames dropped by the signing check: unsigned, another key, replayed"
    )
    counts = Column(
        np.int64, 0, "Messages received per TRACKED_MESSAGES type", shape=(len(TRACKED_MESSAGES),)
    )
    rates = Column(
        np.float64,
        0.0,
        "Measured rate per TRACKED_MESSAGES type",
        unit="Hz",
        shape=(len(TRACKED_MESSAGES),),
    )

    COLUMNS: tuple[Column[Any], ...] = ()
    """Every declared column, in declaration order (filled below the class)."""

    def __init__(self, frame: MissionFrame | None = None, capacity: int = 32) -> None:
        self.frame = frame
        """The mission frame for ENU positions; None until the origin is known."""
        self._cap = max(1, int(capacity))
        self._n = 0
        self.store: dict[str, np.ndarray] = {c.name: c.allocate(self._cap) for c in self.COLUMNS}
        """Column name -> the full-capacity writable array: for the decoders (and the link's
        bookkeeping) only; everyone else reads the column views."""
        self.rows: dict[int, int] = {}
        """System id -> row."""
        self.msg_column: dict[int, int] = {
            getattr(mav, f"MAVLINK_MSG_ID_{name}"): k for k, name in enumerate(TRACKED_MESSAGES)
        }
        """MAVLink message id -> column of ``counts``/``rates``."""
        self.position_version = 0
        """Bumped on every position write; lets readers cache derived arrays."""
        self.gate: PositionGate | None = PositionGate()
        """What a believable position report is; None believes everything."""
        self._enu_cache: tuple[int, MissionFrame | None, np.ndarray] | None = None
        self._rate_clock: float | None = None
        self._rate_counts = np.zeros((self._cap, len(TRACKED_MESSAGES)), dtype=np.int64)

    # ------------------------------------------------------------- rows
    def __len__(self) -> int:
        return self._n

    def __contains__(self, sysid: object) -> bool:
        return sysid in self.rows

    def add(self, sysid: int) -> int:
        """The row of a vehicle, creating it (and growing the arrays) when new."""
        row = self.rows.get(sysid)
        if row is not None:
            return row
        if self._n == self._cap:
            self._grow(2 * self._cap)
        row = self._n
        self._n += 1
        self.store["sysids"][row] = sysid
        self.rows[sysid] = row
        return row

    def _grow(self, cap: int) -> None:
        for c in self.COLUMNS:
            new = c.allocate(cap)
            new[: self._cap] = self.store[c.name]
            self.store[c.name] = new
        counts = np.zeros((cap, len(TRACKED_MESSAGES)), dtype=np.int64)
        counts[: self._cap] = self._rate_counts
        self._rate_counts = counts
        self._cap = cap

    def row_of(self, sysid: int) -> int:
        """The row of a known vehicle (KeyError names the system id otherwise)."""
        try:
            return self.rows[sysid]
        except KeyError:
            raise KeyError(f"no vehicle with system id {sysid}") from None

    def rows_of(self, sysids: Iterable[int]) -> NDArray[np.intp]:
        """Rows of several known vehicles, in the order given."""
        return np.fromiter((self.row_of(int(s)) for s in sysids), dtype=np.intp)

    # ------------------------------------------------------------- derived views
    def column(self, name: str) -> np.ndarray:
        """Any column by name, as a read-only view of the used rows."""
        col = getattr(type(self), name, None)
        if not isinstance(col, Column):
            raise KeyError(f"the vehicle table has no column {name!r}")
        return col.__get__(self)

    @property
    def packet_loss(self) -> NDArray[np.float64]:
        """Fraction of each vehicle's frames lost (from sequence gaps)."""
        rec = self.store["packets_received"][: self._n].astype(np.float64)
        lost = self.store["packets_lost"][: self._n].astype(np.float64)
        total = rec + lost
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(total > 0, lost / np.maximum(total, 1.0), 0.0)

    def positions_enu(self) -> NDArray[np.float64]:
        """(n, 3) mission-frame positions x east, y north, z above home (m); NaN rows
        until a position is heard. Computed for all rows at once and cached until the
        next position write. Raises RuntimeError without a mission frame."""
        if self.frame is None:
            raise RuntimeError("the vehicle table has no mission frame (origin) yet")
        c = self._enu_cache
        if (
            c is not None
            and c[0] == self.position_version
            and c[1] is self.frame
            and len(c[2]) == self._n
        ):
            return c[2]
        n = self._n
        st = self.store
        xyz = self.frame.to_local(st["lat"][:n], st["lon"][:n], st["alt_rel"][:n])
        xyz.setflags(write=False)
        self._enu_cache = (self.position_version, self.frame, xyz)
        return xyz

    def alive(self) -> NDArray[np.bool_]:
        """Vehicles heard and not lost."""
        n = self._n
        return ~self.store["lost"][:n] & ~np.isnan(self.store["last_heard"][:n])

    # ------------------------------------------------------------- rates
    def update_rates(self, now: float, smoothing: float = 0.5) -> None:
        """Refresh ``rates`` from the message counts since the last call (EMA)."""
        n = self._n
        counts = self.store["counts"]
        if self._rate_clock is not None and now > self._rate_clock:
            dt = now - self._rate_clock
            inst = (counts[:n] - self._rate_counts[:n]) / dt
            rates = self.store["rates"]
            old = rates[:n]
            # the first measurement of a stream is taken as it is; later ones are smoothed
            rates[:n] = np.where(old > 0, smoothing * old + (1.0 - smoothing) * inst, inst)
        self._rate_counts[:n] = counts[:n]
        self._rate_clock = now

    # ------------------------------------------------------------- copies
    def state(self, sysid: int) -> VehicleState:
        """A copy of one vehicle's row."""
        r = self.row_of(sysid)
        c = self.store
        try:
            enu = tuple(float(v) for v in self.positions_enu()[r])
        except RuntimeError:
            enu = (np.nan, np.nan, np.nan)
        rec, lost = int(c["packets_received"][r]), int(c["packets_lost"][r])
        return VehicleState(
            sysid=int(c["sysids"][r]),
            network=int(c["network"][r]),
            system_id=int(c["system_id"][r]) or int(c["sysids"][r]) & 0xFF,
            autopilot=Autopilot.from_heartbeat(int(c["autopilot"][r])),
            mode=c["mode"][r],
            armed=bool(c["armed"][r]),
            lat=float(c["lat"][r]),
            lon=float(c["lon"][r]),
            alt_rel=float(c["alt_rel"][r]),
            alt_msl=float(c["alt_msl"][r]),
            position_enu=enu,  # type: ignore[arg-type]
            velocity_enu=tuple(float(v) for v in c["velocities_enu"][r]),  # type: ignore[arg-type]
            heading=float(c["heading"][r]),
            gps_fix=int(c["gps_fix"][r]),
            satellites=int(c["satellites"][r]),
            battery_voltage=float(c["battery_voltage"][r]),
            battery_remaining=float(c["battery_remaining"][r]),
            system_status=int(c["system_status"][r]),
            landed_state=int(c["landed_state"][r]),
            last_heard=float(c["last_heard"][r]),
            lost=bool(c["lost"][r]),
            packet_loss=lost / (rec + lost) if rec + lost else 0.0,
            rates={name: float(c["rates"][r, k]) for k, name in enumerate(TRACKED_MESSAGES)},
            signing_rejected=int(c["signing_rejected"][r]),
        )

    def states(self, sysids: Sequence[int] | None = None) -> list[VehicleState]:
        """Copies of several rows (all, in sysid order, by default)."""
        ids = sorted(self.rows) if sysids is None else list(sysids)
        return [self.state(s) for s in ids]


VehicleTable.COLUMNS = tuple(v for v in vars(VehicleTable).values() if isinstance(v, Column))


# ================================================================ decoders
# One per message: decode(table, message, row, now) stores its fields into the row.
Decoder = Callable[[VehicleTable, Any, int, float], None]


def decode_heartbeat(t: VehicleTable, m: Any, row: int, now: float) -> None:
    st = t.store
    st["last_heartbeat"][row] = now
    st["autopilot"][row] = m.autopilot
    st["mav_type"][row] = m.type
    st["base_mode"][row] = m.base_mode
    st["system_status"][row] = m.system_status
    st["armed"][row] = bool(m.base_mode & _ARMED)
    if m.custom_mode != st["custom_mode"][row] or st["mode"][row] is None:
        st["custom_mode"][row] = m.custom_mode
        st["mode"][row] = decode_mode(m.autopilot, m.custom_mode, m.base_mode)


def decode_global_position_int(t: VehicleTable, m: Any, row: int, now: float) -> None:
    st = t.store
    held_ms = st["position_boot_ms"][row]
    if 0 <= m.time_boot_ms < held_ms and held_ms - m.time_boot_ms < 10_000:
        st["stale_positions"][row] += 1  # older than the one held: reordered by the radio
        return
    lat, lon, alt = m.lat * 1e-7, m.lon * 1e-7, m.relative_alt * 1e-3
    gate = t.gate
    if gate is not None and not _believed(t, gate, row, lat, lon, alt, m.time_boot_ms, now):
        return
    st["position_boot_ms"][row] = m.time_boot_ms
    st["lat"][row] = lat
    st["lon"][row] = lon
    st["alt_msl"][row] = m.alt * 1e-3
    st["alt_rel"][row] = alt
    v = st["velocities_enu"]  # NED cm/s -> ENU m/s, scalar stores (geo.ned_to_enu allocates)
    v[row, 0] = m.vy * 0.01
    v[row, 1] = m.vx * 0.01
    v[row, 2] = m.vz * -0.01
    st["heading"][row] = m.hdg * 0.01 if m.hdg != _UINT16_MAX else _NAN
    st["last_position"][row] = now
    t.position_version += 1


def _believed(
    t: VehicleTable,
    gate: PositionGate,
    row: int,
    lat: float,
    lon: float,
    alt: float,
    boot_ms: int,
    now: float,
) -> bool:
    """Judge one position report against the last believed one (scalar arithmetic: this
    runs for every report). Marks the vehicle degraded or, after ``rejoin_s`` of
    plausible reports, believed again. True when the report is to be stored."""
    st = t.store
    why = ""
    if lat == 0.0 and lon == 0.0:
        why = "position 0/0"
    elif t.frame is not None:
        dn = (lat - t.frame.lat) * _M_PER_DEG
        de = (lon - t.frame.lon) * _M_PER_DEG * math.cos(math.radians(t.frame.lat))
        if math.hypot(dn, de) > gate.far_m:
            why = f"position {math.hypot(dn, de) / 1000:.1f} km from the origin"
    held_lat = st["lat"][row]
    if not why and not math.isnan(held_lat):
        dn = (lat - held_lat) * _M_PER_DEG
        de = (lon - st["lon"][row]) * _M_PER_DEG * math.cos(math.radians(lat))
        dh, dv = math.hypot(dn, de), abs(alt - st["alt_rel"][row])
        dt = (boot_ms - st["position_boot_ms"][row]) * 1e-3
        if not gate.plausible(dh, dv, dt):
            why = f"position jumped {dh:.0f} m (up {dv:.0f} m) in {max(dt, 0.0):.2f} s"
    if why:
        st["position_rejects"][row] += 1
        st["consistent_since"][row] = _NAN
        if not st["degraded"][row] or not str(st["degraded_reason"][row]).startswith("GPS fix"):
            st["degraded"][row] = True
            st["degraded_reason"][row] = why
        return False
    if st["degraded"][row] and not str(st["degraded_reason"][row]).startswith("GPS fix"):
        since = st["consistent_since"][row]
        if math.isnan(since):
            st["consistent_since"][row] = now
        elif now - since >= gate.rejoin_s:
            st["degraded"][row] = False
            st["degraded_reason"][row] = ""
    return True


def decode_gps_raw_int(t: VehicleTable, m: Any, row: int, now: float) -> None:
    st = t.store
    st["gps_fix"][row] = m.fix_type
    gate = t.gate
    if gate is not None and st["armed"][row]:  # on the ground a fix is waited for, not judged
        reason = str(st["degraded_reason"][row])
        if m.fix_type < gate.min_fix:
            st["degraded"][row] = True
            st["degraded_reason"][row] = f"GPS fix {m.fix_type} (below {gate.min_fix})"
            st["consistent_since"][row] = _NAN
        elif reason.startswith("GPS fix"):
            since = st["consistent_since"][row]
            if math.isnan(since):
                st["consistent_since"][row] = now
            elif now - since >= gate.rejoin_s:
                st["degraded"][row] = False
                st["degraded_reason"][row] = ""
    st["satellites"][row] = m.satellites_visible if m.satellites_visible != 255 else -1


def decode_sys_status(t: VehicleTable, m: Any, row: int, now: float) -> None:
    st = t.store
    volts = m.voltage_battery * 1e-3 if m.voltage_battery != _UINT16_MAX else _NAN
    st["battery_voltage"][row] = volts
    st["battery_remaining"][row] = m.battery_remaining if m.battery_remaining >= 0 else _NAN
    if m.onboard_control_sensors_present & _PREARM:
        st["prearm"][row] = 1 if m.onboard_control_sensors_health & _PREARM else 0


def decode_extended_sys_state(t: VehicleTable, m: Any, row: int, now: float) -> None:
    t.store["landed_state"][row] = m.landed_state


DECODERS: dict[int, Decoder] = {
    mav.MAVLINK_MSG_ID_HEARTBEAT: decode_heartbeat,
    mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: decode_global_position_int,
    mav.MAVLINK_MSG_ID_GPS_RAW_INT: decode_gps_raw_int,
    mav.MAVLINK_MSG_ID_SYS_STATUS: decode_sys_status,
    mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: decode_extended_sys_state,
}
"""Message id -> the decoder that stores it into the table."""
