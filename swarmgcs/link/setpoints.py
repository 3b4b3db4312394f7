"""The setpoint streamer: what the ground station last asked each vehicle to do.

``SetpointStreamer`` encodes one SET_POSITION_TARGET_GLOBAL_INT per vehicle (the codec
lays out all frames of one send at once), sends each down the vehicle's route, and keeps
the last setpoint sent to each vehicle. Its keep-alive resends that setpoint, with zero
velocity, as a hold when the caller falls silent for longer than the vehicle's family
tolerates (``AutopilotFamily.setpoint_keepalive_s``: ArduPilot GUIDED stops a velocity
target after 3 s, PX4 leaves OFFBOARD below 2 Hz). The vehicle table is only read here:
data flows table -> law -> setpoints -> wire.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping

import numpy as np
from numpy.typing import ArrayLike
from pymavlink.dialects.v20 import ardupilotmega as mav

from swarmgcs.geo import enu_to_ned

from .autopilots import ARDUPILOT, FAMILIES
from .commands import LinkError, UnknownVehicleError
from .state import VehicleTable
from .transports import Peer

__all__ = ["TYPE_MASK_POS_VEL", "SetpointStreamer"]

TYPE_MASK_POS_VEL = 0x0DC0
"""SET_POSITION_TARGET type_mask: position + velocity; acceleration, yaw, yaw rate ignored."""


class SetpointStreamer:
    """Outbound setpoints and their keep-alive, one row per vehicle-table row."""

    def __init__(
        self, table: VehicleTable, routes: Mapping[int, Peer], clock: Callable[[], float]
    ) -> None:
        self.table = table
        self.routes = routes
        """Vehicle id -> the peer to send to (the ground station's routes)."""
        self._clock = clock
        self.boot_time = 0.0
        """Mission time that SET_POSITION_TARGET's time_boot_ms counts from (the ground
        station sets it when it starts)."""
        self._lat_e7 = np.zeros(0, dtype=np.int32)
        """Last setpoint sent: latitude (degE7)."""
        self._lon_e7 = np.zeros(0, dtype=np.int32)
        """Last setpoint sent: longitude (degE7)."""
        self._alt = np.zeros(0)
        """Last setpoint sent: metres above home."""
        self._time = np.zeros(0)
        """Mission time of the last setpoint sent (-inf: never)."""
        self._active = np.zeros(0, dtype=bool)
        """The keep-alive holds this vehicle at its last setpoint."""

    def _fit(self) -> None:
        n = len(self.table)
        if n <= self._active.size:
            return
        cap = max(n, 2 * self._active.size, 32)
        grow = cap - self._active.size
        self._lat_e7 = np.concatenate([self._lat_e7, np.zeros(grow, dtype=np.int32)])
        self._lon_e7 = np.concatenate([self._lon_e7, np.zeros(grow, dtype=np.int32)])
        self._alt = np.concatenate([self._alt, np.full(grow, np.nan)])
        self._time = np.concatenate([self._time, np.full(grow, -np.inf)])
        self._active = np.concatenate([self._active, np.zeros(grow, dtype=bool)])

    # ------------------------------------------------------------- sending
    def send(
        self,
        sysids: ArrayLike,
        lat: ArrayLike,
        lon: ArrayLike,
        alt_rel: ArrayLike,
        vel_enu: ArrayLike | None = None,
    ) -> int:
        """One SET_POSITION_TARGET_GLOBAL_INT per vehicle (MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        type_mask 0x0DC0): position (deg, deg, m above home) and velocity (n, 3) ENU m/s.

        Returns the number sent. Raises UnknownVehicleError for a system id never heard and
        ValueError for a non-finite setpoint (naming the vehicles). The last setpoint is
        kept; the keep-alive resends it as a hold when the caller falls silent."""
        ids = np.atleast_1d(np.asarray(sysids, dtype=np.int64))
        n = ids.size
        t = self.table
        try:
            rows = np.fromiter((t.rows[s] for s in ids.tolist()), dtype=np.intp, count=n)
        except KeyError as exc:
            raise UnknownVehicleError(int(exc.args[0])) from None
        lat_a = np.broadcast_to(np.asarray(lat, dtype=np.float64), (n,))
        lon_a = np.broadcast_to(np.asarray(lon, dtype=np.float64), (n,))
        alt_a = np.broadcast_to(np.asarray(alt_rel, dtype=np.float64), (n,))
        vel = np.zeros((n, 3)) if vel_enu is None else np.asarray(vel_enu, dtype=np.float64)
        vel = np.broadcast_to(vel, (n, 3))
        finite = np.isfinite(lat_a) & np.isfinite(lon_a) & np.isfinite(alt_a)
        finite &= np.isfinite(vel).all(axis=1)
        if not finite.all():
            bad = ids[~finite].tolist()
            raise ValueError(f"non-finite setpoint for vehicles {bad[:10]}")
        lat_e7 = np.rint(lat_a * 1e7).astype(np.int32)
        lon_e7 = np.rint(lon_a * 1e7).astype(np.int32)
        return self._send_rows(rows, lat_e7, lon_e7, alt_a, vel, self._clock())

    def send_enu(
        self, sysids: ArrayLike, pos_enu: ArrayLike, vel_enu: ArrayLike | None = None
    ) -> int:
        """The same with positions (n, 3) in the mission frame (x east, y north, z above home)."""
        frame = self.table.frame
        if frame is None:
            raise LinkError("no mission origin yet: cannot turn ENU setpoints into lat/lon")
        lat, lon, alt = frame.from_local(np.asarray(pos_enu, dtype=np.float64).reshape(-1, 3))
        return self.send(sysids, lat, lon, alt, vel_enu)

    def hold(self, sysids: Iterable[int]) -> int:
        """Stream a setpoint at each vehicle's present position with zero velocity."""
        ids = [int(s) for s in sysids]
        t = self.table
        rows = t.rows_of(ids)
        return self.send(ids, t.lat[rows], t.lon[rows], t.alt_rel[rows], None)

    def stop(self, sysids: Iterable[int] | None = None) -> None:
        """Stop the keep-alive for these vehicles (all by default)."""
        self._fit()
        if sysids is None:
            self._active[:] = False
            return
        for s in sysids:
            r = self.table.rows.get(int(s))
            if r is not None:
                self._active[r] = False

    def streaming(self, sysid: int, within: float) -> bool:
        """Setpoints are streaming to this vehicle, the last one at most ``within`` s ago."""
        r = self.table.rows.get(sysid)
        if r is None or r >= self._active.size:
            return False
        return bool(self._active[r]) and self._clock() - self._time[r] < within

    def active(self) -> np.ndarray:
        """(n,) by table row: the keep-alive holds this vehicle (a copy)."""
        self._fit()
        return self._active[: len(self.table)].copy()

    # ------------------------------------------------------------- keep-alive
    @staticmethod
    def keepalive_step() -> float:
        """How often the keep-alive checks: a quarter of the shortest family limit."""
        return 0.25 * min(f.setpoint_keepalive_s for f in (ARDUPILOT, *FAMILIES.values()))

    def keepalive_tick(self, now: float) -> None:
        """Resend the last setpoint, as a hold, to every vehicle whose caller has been
        silent so long that the next check would exceed its family's limit."""
        n = len(self.table)
        self._fit()
        if not n:
            return
        active = self._active[:n]
        if not active.any():
            return
        autopilot = self.table.autopilot
        limit = np.full(n, ARDUPILOT.setpoint_keepalive_s)
        for ap, family in FAMILIES.items():
            limit[autopilot == ap] = family.setpoint_keepalive_s
        step = self.keepalive_step()
        due = np.flatnonzero(active & (now - self._time[:n] >= limit - step))
        if due.size:
            self._send_rows(
                due,
                self._lat_e7[due],
                self._lon_e7[due],
                self._alt[due],
                np.zeros((due.size, 3)),
                now,
            )

    # ------------------------------------------------------------- encoding
    def _send_rows(self, rows, lat_e7, lon_e7, alt, vel_enu, now: float) -> int:
        """Encode and send one setpoint per row (the codec lays out all frames at once)."""
        self._fit()
        t = self.table
        rows = np.asarray(rows, dtype=np.intp)
        routes = self.routes
        peers = []
        seqs = []
        keep = []
        for k, vid in enumerate(t.sysids[rows].tolist()):
            peer = routes.get(vid)
            if peer is None:
                continue
            peers.append(peer)
            seqs.append(peer.seq)
            peer.seq = (peer.seq + 1) & 0xFF
            keep.append(k)
        vel = np.asarray(vel_enu, dtype=np.float64)
        sel = np.asarray(keep, dtype=np.intp)
        r = rows[sel]
        boot_ms = int((now - self.boot_time) * 1000) & 0xFFFFFFFF
        system_id = t.system_id
        compid = t.compid
        by_codec: dict[int, list[int]] = {}
        for k, peer in enumerate(peers):
            by_codec.setdefault(id(peer.conn.codec), []).append(k)
        for idx in by_codec.values():
            ii = np.asarray(idx, dtype=np.intp)
            ned = enu_to_ned(vel[sel[ii]])
            codec = peers[idx[0]].conn.codec
            frames = codec.encode_setpoints(
                [seqs[k] for k in idx],
                system_id[r[ii]],
                compid[r[ii]],
                boot_ms,
                mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                TYPE_MASK_POS_VEL,
                np.asarray(lat_e7)[sel[ii]],
                np.asarray(lon_e7)[sel[ii]],
                np.asarray(alt, dtype=np.float64)[sel[ii]],
                ned[:, 0],
                ned[:, 1],
                ned[:, 2],
            )
            for k, fr in zip(idx, frames, strict=True):
                p = peers[k]
                p.conn.write(fr, p.addr)
        self._lat_e7[rows] = lat_e7
        self._lon_e7[rows] = lon_e7
        self._alt[rows] = alt
        self._time[rows] = now
        self._active[rows] = True
        return len(peers)
