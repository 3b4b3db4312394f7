"""The vehicle state table: one row per vehicle, every column a numpy array.

The link writes rows as telemetry arrives (one scalar write per field, no allocation);
the formation law reads whole columns at once (``positions_enu()``, ``velocities_enu``).
A vehicle gets its row when its first heartbeat is heard and keeps it for the table's
life; rows are never reused, so a row index is a stable handle. The arrays grow by
doubling; read them through the properties, which return views of the used rows (a
view taken before the table grew keeps the old storage: take it again after growth).

Units: degrees, metres, metres per second, seconds of the ground station's monotonic
clock. NaN means "not heard yet".
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import ardupilotmega as mav

from swarmgcs.geo import MissionFrame

from .modes import Autopilot, FlightMode

__all__ = ["TRACKED_MESSAGES", "VehicleState", "VehicleTable"]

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

# name -> (dtype, per-row shape, fill value)
_COLUMNS: dict[str, tuple[type | str, tuple[int, ...], object]] = {
    "sysid": (np.int32, (), 0),  # the vehicle id: network * 256 + system id
    "system_id": (np.int32, (), 0),  # MAVLink system id on the wire
    "network": (np.int32, (), 0),
    "compid": (np.int32, (), 0),
    "autopilot": (np.int32, (), int(Autopilot.INVALID)),
    "mav_type": (np.int32, (), 0),
    "base_mode": (np.int32, (), 0),
    "custom_mode": (np.int64, (), -1),
    "system_status": (np.int32, (), 0),
    "armed": (np.bool_, (), False),
    "mode": (object, (), None),
    "lat": (np.float64, (), np.nan),
    "lon": (np.float64, (), np.nan),
    "alt_msl": (np.float64, (), np.nan),
    "alt_rel": (np.float64, (), np.nan),
    "vel_enu_": (np.float64, (3,), np.nan),
    "heading": (np.float64, (), np.nan),
    "gps_fix": (np.int32, (), 0),
    "satellites": (np.int32, (), -1),
    "battery_voltage": (np.float64, (), np.nan),
    "battery_remaining": (np.float64, (), np.nan),
    "prearm": (np.int8, (), -1),  # SYS_STATUS pre-arm bit: 1 passing, 0 failing, -1 unknown
    "landed_state": (np.int32, (), mav.MAV_LANDED_STATE_UNDEFINED),
    "first_heard": (np.float64, (), np.nan),
    "last_heard": (np.float64, (), np.nan),
    "last_heartbeat": (np.float64, (), np.nan),
    "last_position": (np.float64, (), np.nan),
    "lost": (np.bool_, (), False),
    "streams_requested": (np.bool_, (), False),
    "packets_received": (np.int64, (), 0),
    "packets_lost": (np.int64, (), 0),
    "counts_": (np.int64, (len(TRACKED_MESSAGES),), 0),
    "rates_": (np.float64, (len(TRACKED_MESSAGES),), 0.0),
}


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

    @property
    def mode_label(self) -> str:
        return self.mode.label if self.mode is not None else "?"


class VehicleTable:
    """Array-backed state of every vehicle the ground station has heard."""

    def __init__(self, frame: MissionFrame | None = None, capacity: int = 32) -> None:
        self.frame = frame
        """The mission frame for ENU positions; None until the origin is known."""
        self._cap = max(1, int(capacity))
        self._n = 0
        self._cols: dict[str, np.ndarray] = {}
        for name, (dtype, shape, fill) in _COLUMNS.items():
            self._cols[name] = np.full((self._cap, *shape), fill, dtype=dtype)
        self.rows: dict[int, int] = {}
        """System id -> row."""
        self.msg_column: dict[int, int] = {
            getattr(mav, f"MAVLINK_MSG_ID_{name}"): k for k, name in enumerate(TRACKED_MESSAGES)
        }
        """MAVLink message id -> column of ``counts``/``rates``."""
        self.position_version = 0
        """Bumped on every position write; lets readers cache derived arrays."""
        self._enu_cache: tuple[int, MissionFrame | None, np.ndarray] | None = None
        self._rate_clock: float | None = None
        self._rate_counts = np.zeros((self._cap, len(TRACKED_MESSAGES)), dtype=np.int64)
        self._bind()

    def _bind(self) -> None:
        # Attributes are the full-capacity arrays, for the writers' scalar stores.
        for name, arr in self._cols.items():
            setattr(self, "_" + name.rstrip("_"), arr)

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
        self._sysid[row] = sysid
        self.rows[sysid] = row
        return row

    def _grow(self, cap: int) -> None:
        for name, (dtype, shape, fill) in _COLUMNS.items():
            new = np.full((cap, *shape), fill, dtype=dtype)
            new[: self._cap] = self._cols[name]
            self._cols[name] = new
        counts = np.zeros((cap, len(TRACKED_MESSAGES)), dtype=np.int64)
        counts[: self._cap] = self._rate_counts
        self._rate_counts = counts
        self._cap = cap
        self._bind()

    def row_of(self, sysid: int) -> int:
        """The row of a known vehicle (KeyError names the system id otherwise)."""
        try:
            return self.rows[sysid]
        except KeyError:
            raise KeyError(f"no vehicle with system id {sysid}") from None

    def rows_of(self, sysids: Iterable[int]) -> NDArray[np.intp]:
        """Rows of several known vehicles, in the order given."""
        return np.fromiter((self.row_of(int(s)) for s in sysids), dtype=np.intp)

    # ------------------------------------------------------------- columns (views)
    def column(self, name: str) -> np.ndarray:
        """Any column by name, as a view of the used rows."""
        key = name if name in self._cols else name + "_"
        return self._cols[key][: self._n]

    def __getattr__(self, name: str) -> np.ndarray:
        # Public read access to every column: table.lat, table.armed, table.gps_fix, ...
        cols = self.__dict__.get("_cols")
        if cols is not None and name in cols:
            return cols[name][: self.__dict__["_n"]]
        raise AttributeError(name)

    @property
    def sysids(self) -> NDArray[np.int32]:
        """Vehicle ids by row (the MAVLink system id on network 0)."""
        return self._cols["sysid"][: self._n]

    @property
    def velocities_enu(self) -> NDArray[np.float64]:
        """(n, 3) velocity east, north, up (m/s)."""
        return self._cols["vel_enu_"][: self._n]

    @property
    def counts(self) -> NDArray[np.int64]:
        """(n, len(TRACKED_MESSAGES)) messages received per vehicle and type."""
        return self._cols["counts_"][: self._n]

    @property
    def rates(self) -> NDArray[np.float64]:
        """(n, len(TRACKED_MESSAGES)) measured messages per second per vehicle and type."""
        return self._cols["rates_"][: self._n]

    @property
    def packet_loss(self) -> NDArray[np.float64]:
        """Fraction of each vehicle's frames lost (from sequence gaps)."""
        rec = self._cols["packets_received"][: self._n].astype(np.float64)
        lost = self._cols["packets_lost"][: self._n].astype(np.float64)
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
        xyz = self.frame.to_local(self._lat[:n], self._lon[:n], self._alt_rel[:n])
        xyz.setflags(write=False)
        self._enu_cache = (self.position_version, self.frame, xyz)
        return xyz

    def alive(self) -> NDArray[np.bool_]:
        """Vehicles heard and not lost."""
        return ~self._cols["lost"][: self._n] & ~np.isnan(self._cols["last_heard"][: self._n])

    # ------------------------------------------------------------- rates
    def update_rates(self, now: float, smoothing: float = 0.5) -> None:
        """Refresh ``rates`` from the message counts since the last call (EMA)."""
        n = self._n
        counts = self._cols["counts_"]
        if self._rate_clock is not None and now > self._rate_clock:
            dt = now - self._rate_clock
            inst = (counts[:n] - self._rate_counts[:n]) / dt
            rates = self._cols["rates_"]
            old = rates[:n]
            # the first measurement of a stream is taken as it is; later ones are smoothed
            rates[:n] = np.where(old > 0, smoothing * old + (1.0 - smoothing) * inst, inst)
        self._rate_counts[:n] = counts[:n]
        self._rate_clock = now

    # ------------------------------------------------------------- copies
    def state(self, sysid: int) -> VehicleState:
        """A copy of one vehicle's row."""
        r = self.row_of(sysid)
        c = self._cols
        try:
            enu = tuple(float(v) for v in self.positions_enu()[r])
        except RuntimeError:
            enu = (np.nan, np.nan, np.nan)
        rec, lost = int(c["packets_received"][r]), int(c["packets_lost"][r])
        return VehicleState(
            sysid=int(c["sysid"][r]),
            network=int(c["network"][r]),
            system_id=int(c["system_id"][r]) or int(c["sysid"][r]) & 0xFF,
            autopilot=Autopilot.from_heartbeat(int(c["autopilot"][r])),
            mode=c["mode"][r],
            armed=bool(c["armed"][r]),
            lat=float(c["lat"][r]),
            lon=float(c["lon"][r]),
            alt_rel=float(c["alt_rel"][r]),
            alt_msl=float(c["alt_msl"][r]),
            position_enu=enu,  # type: ignore[arg-type]
            velocity_enu=tuple(float(v) for v in c["vel_enu_"][r]),  # type: ignore[arg-type]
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
            rates={name: float(c["rates_"][r, k]) for k, name in enumerate(TRACKED_MESSAGES)},
        )

    def states(self, sysids: Sequence[int] | None = None) -> list[VehicleState]:
        """Copies of several rows (all, in sysid order, by default)."""
        ids = sorted(self.rows) if sysids is None else list(sysids)
        return [self.state(s) for s in ids]
