"""``--truth-log FILE``: where every vehicle really is, 10 times a simulated second, as CSV.

What the vehicles report may be wrong on purpose (:mod:`sitl.gpserror`) and the link
may lose it (:mod:`sitl.impair`); this file is the simulator's own truth, for a test or
an after-flight comparison with what the ground station saw. One header line, then
one row per vehicle per sample::

    t_s,sysid,lat,lon,alt_m,east_m,north_m,up_m
    0.000,1,-35.363262000,149.165237000,584.000,0.000,0.000,0.000

``t_s``: simulated seconds (the tick the sample was taken at: the first tick at or
after each multiple of the period); ``sysid``: the vehicle's system id; ``lat``,
``lon`` (deg), ``alt_m`` (m above the ellipsoid, = AMSL here): WGS-84; ``east_m``,
``north_m``, ``up_m``: the world's ENU frame, metres from ``--home`` (the simulator's
local tangent plane origin). Rows of one sample are in vehicle order.

The file is flushed to the operating system at least once a second of wall time (and
at close), so a killed simulator loses at most its last second. This module must not
import swarmgcs.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from sitl.geodesy import LocalTangentPlane
    from sitl.world import World

HEADER = "t_s,sysid,lat,lon,alt_m,east_m,north_m,up_m"
DEFAULT_PERIOD_S = 0.1
"""s of simulated time between samples (10 Hz)."""
FLUSH_EVERY_S = 1.0
"""s of wall time: the longest a written row waits in Python's buffer."""
_EPS_S = 1e-6


class TruthLog:
    """Samples ``world`` (about ``ltp``) into ``path``; :meth:`tick` after every server tick.

    The first sample is taken at construction (the world's current time).
    """

    def __init__(
        self,
        path: str | Path,
        world: World,
        ltp: LocalTangentPlane,
        sysids: Sequence[int],
        *,
        period_s: float = DEFAULT_PERIOD_S,
        flush_every_s: float = FLUSH_EVERY_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not period_s > 0:
            raise ValueError("the truth log's period must be positive")
        self.path = Path(path)
        self.world = world
        self.ltp = ltp
        self.sysids = [str(int(s)) for s in sysids]
        self.period_s = period_s
        self.flush_every_s = flush_every_s
        self.clock = clock
        self.file = open(self.path, "w", encoding="ascii", newline="")  # noqa: SIM115 - kept open
        self.file.write(HEADER + "\n")
        self.rows = 0
        """Rows written (vehicles x samples)."""
        self.samples = 0
        self._k = round(world.time_s / period_s)
        """Index of the next sample on the period's grid."""
        self.sample(world.time_s)
        self._flushed = clock()
        self.file.flush()

    def tick(self, now: float) -> None:
        """After a server tick at simulated time ``now``: sample if one is due, flush if a
        second of wall time has gone since the last flush."""
        if now + _EPS_S >= self._k * self.period_s:
            self.sample(now)
        wall = self.clock()
        if wall - self._flushed >= self.flush_every_s:
            self.file.flush()
            self._flushed = wall

    def sample(self, now: float) -> None:
        """Write one row per vehicle for simulated time ``now``; the next is a period on."""
        pos = self.world.position_enu
        lat, lon, alt = self.ltp.enu_to_geodetic(pos)
        t = f"{now:.3f}"
        lines = [
            f"{t},{s},{la:.9f},{lo:.9f},{al:.3f},{e:.3f},{n:.3f},{u:.3f}\n"
            for s, la, lo, al, (e, n, u) in zip(
                self.sysids, lat.tolist(), lon.tolist(), alt.tolist(), pos.tolist(), strict=True
            )
        ]
        self.file.write("".join(lines))
        self.rows += len(lines)
        self.samples += 1
        # the next multiple of the period after now (a slow tick skips missed samples)
        self._k = max(self._k + 1, int((now + _EPS_S) / self.period_s) + 1)

    def close(self) -> None:
        if not self.file.closed:
            self.file.flush()
            self.file.close()
