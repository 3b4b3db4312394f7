"""The simulator's truth, read back: safety measured by where the vehicles really were.

The bundled SITL writes every vehicle's true position at 10 Hz of simulated time
(``--truth-log``, CSV ``t_s,sysid,lat,lon,alt_m,east_m,north_m,up_m``, ENU about the SITL
home). What the ground station believes can be wrong (a GPS glitch, a late radio); this is
what a collision would have been measured by.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["TrueSeparation", "true_min_separation"]


@dataclass(frozen=True)
class TrueSeparation:
    min_m: float
    """m: the closest two airborne vehicles truly came (inf: never two in the air)."""
    t_s: float
    """s of simulated time when they did (NaN: never)."""
    pair: tuple[int, int]
    """Their vehicle ids ((0, 0): none): the system ids, or ``vehicle_ids`` given."""
    samples: int
    """Time samples read."""


def true_min_separation(
    path: str | Path, min_up_m: float = 1.0, vehicle_ids: Sequence[int] | None = None
) -> TrueSeparation:
    """The closest approach of two vehicles both higher than ``min_up_m`` in a truth log.

    ``vehicle_ids``: the ground station's id of each vehicle in the log's vehicle order
    (the rows of a sample are in that order), for a simulator whose system ids wrap past
    250 (its ports tell them apart, so the ground station tells them apart by network);
    without it the pair is named by the log's system ids."""
    with open(path) as f:
        f.readline()  # the header
        body = f.read()
    if not body.strip():
        return TrueSeparation(math.inf, math.nan, (0, 0), 0)
    data = np.loadtxt(body.splitlines(), delimiter=",", ndmin=2)
    if data.size == 0:
        return TrueSeparation(math.inf, math.nan, (0, 0), 0)
    t, sysid, enu = data[:, 0], data[:, 1].astype(int), data[:, 5:8]
    if vehicle_ids is not None:  # a sample's rows are in vehicle order: their index in it
        first = np.flatnonzero(np.r_[True, t[1:] != t[:-1]])
        index = np.arange(t.size) - np.repeat(first, np.diff(np.r_[first, t.size]))
        sysid = np.asarray(vehicle_ids)[index]
    order = np.argsort(t, kind="stable")
    t, sysid, enu = t[order], sysid[order], enu[order]
    times, starts = np.unique(t, return_index=True)
    ends = np.append(starts[1:], t.size)
    best = TrueSeparation(math.inf, math.nan, (0, 0), int(times.size))
    for when, a, b in zip(times.tolist(), starts.tolist(), ends.tolist(), strict=True):
        p = enu[a:b]
        up = p[:, 2] > min_up_m
        if up.sum() < 2:
            continue
        q, ids = p[up], sysid[a:b][up]
        d, k = cKDTree(q).query(q, k=2)
        i = int(np.argmin(d[:, 1]))
        if d[i, 1] < best.min_m:
            pair = tuple(sorted((int(ids[i]), int(ids[k[i, 1]]))))
            best = TrueSeparation(float(d[i, 1]), when, pair, best.samples)  # type: ignore[arg-type]
    return best
