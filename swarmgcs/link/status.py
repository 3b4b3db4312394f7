"""``swarmgcs status``: connect, listen a few seconds, print the vehicles found.

    swarmgcs status --connect udpout:127.0.0.1:14541-14545
    swarmgcs status --connect udpin:0.0.0.0:14550 --watch

Exit code 0 when at least one vehicle answered, 1 when none did, 2 for a bad argument.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TextIO

from swarmgcs.ids import compact_ids

from .commands import LinkError
from .gcs import GroundStation
from .signatures import SigningKeyError, load_key
from .state import VehicleState
from .urls import URLError, parse_urls

__all__ = ["add_arguments", "format_table", "run"]

_GPS_FIX = {0: "none", 1: "none", 2: "2D", 3: "3D", 4: "DGPS", 5: "RTKfl", 6: "RTK", 7: "static"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--connect",
        "-c",
        action="append",
        required=True,
        metavar="URL[,URL...]",
        help="vehicles to talk to: udpin:HOST:PORT, udpout:HOST:PORT[-LAST], tcp:HOST:PORT, "
        "/dev/ttyUSB0,57600 (repeat or separate with commas)",
    )
    parser.add_argument(
        "--wait",
        type=float,
        default=3.0,
        metavar="S",
        help="seconds to listen before printing (default 3)",
    )
    parser.add_argument(
        "--count", type=int, default=None, help="print as soon as this many vehicles are found"
    )
    parser.add_argument("--watch", action="store_true", help="keep refreshing until Ctrl-C")
    parser.add_argument(
        "--interval", type=float, default=1.0, metavar="S", help="refresh period with --watch"
    )
    parser.add_argument(
        "--system-id", type=int, default=255, help="our MAVLink system id (default 255)"
    )
    parser.add_argument(
        "--signing-key",
        type=Path,
        default=None,
        metavar="FILE",
        help="MAVLink 2 signing key file: sign what we send, drop what vehicles send unsigned "
        "or signed with another key (the REJECTED column counts it)",
    )
    parser.add_argument(
        "--no-streams",
        action="store_true",
        help="do not ask the vehicles for telemetry streams (only listen)",
    )


def _fmt(value: float, spec: str, missing: str = "-") -> str:
    return (
        missing
        if value is None or (isinstance(value, float) and math.isnan(value))
        else (format(value, spec))
    )


def format_table(
    states: Sequence[VehicleState], now: float, rejected: dict[int, int] | None = None
) -> str:
    """The status table: one line per vehicle. With ``rejected`` (signing on: vehicle id ->
    frames the signing check dropped) a REJECTED column, and a line for the ids that are
    not vehicles heard (an attacker's, or a vehicle's without the key)."""
    header = (
        f"{'SYSID':>5} {'AUTOPILOT':<9} {'MODE':<12} {'ARMED':<5} {'GPS':<5} {'SATS':>4} "
        f"{'BATT V':>6} {'BATT%':>5} {'LAT':>11} {'LON':>12} {'ALT m':>7} {'HEARD':>7}"
    )
    if rejected is not None:
        header += f" {'REJECTED':>8}"
    lines = [header]
    for s in states:
        sats = str(s.satellites) if s.satellites >= 0 else "-"
        heard = now - s.last_heard
        heard_txt = "LOST" if s.lost else f"{heard:.1f}s"
        ident = str(s.sysid) if s.network == 0 else f"{s.network}:{s.system_id}"
        lines.append(
            f"{ident:>5} {s.autopilot.label:<9} {s.mode_label:<12} "
            f"{'yes' if s.armed else 'no':<5} {_GPS_FIX.get(s.gps_fix, str(s.gps_fix)):<5} "
            f"{sats:>4} {_fmt(s.battery_voltage, '.2f'):>6} {_fmt(s.battery_remaining, '.0f'):>5} "
            f"{_fmt(s.lat, '.7f'):>11} {_fmt(s.lon, '.7f'):>12} {_fmt(s.alt_rel, '.2f'):>7} "
            f"{heard_txt:>7}" + ("" if rejected is None else f" {rejected.get(s.sysid, 0):>8}")
        )
    n = len(states)
    lines.append(f"{n} vehicle{'s' if n != 1 else ''} found")
    strangers = {k: v for k, v in (rejected or {}).items() if k not in {s.sysid for s in states}}
    if strangers:
        lines.append(
            f"signing check dropped {sum(strangers.values())} frames from system ids not heard "
            f"signed: {compact_ids(strangers)}"
        )
    return "\n".join(lines)


async def _status(args: argparse.Namespace, urls, out: TextIO) -> int:
    key = load_key(args.signing_key) if args.signing_key is not None else None
    gcs = GroundStation(
        urls, system_id=args.system_id, request_streams=not args.no_streams, signing_key=key
    )
    async with gcs:
        if args.count:
            with contextlib.suppress(TimeoutError):  # print what was found anyway
                await gcs.wait_for_vehicles(args.count, timeout=args.wait, need_position=True)
        else:
            await asyncio.sleep(args.wait)
        warned = False
        while True:
            if gcs.first_duplicate is not None and not warned:
                print(f"swarmgcs status: warning: {gcs.describe_duplicates()}", file=sys.stderr)
                warned = True
            rejected = gcs.signing_rejected() if key is not None else None
            text = format_table(gcs.table.states(), gcs.now(), rejected)
            if args.watch:
                out.write("\x1b[H\x1b[2J")
            out.write(text + "\n")
            out.flush()
            if not args.watch:
                return 0 if len(gcs.table) else 1
            await asyncio.sleep(args.interval)


def run(args: argparse.Namespace) -> int:
    try:
        urls = parse_urls(args.connect)
    except URLError as exc:
        print(f"swarmgcs status: {exc}", file=sys.stderr)
        return 2
    try:
        return asyncio.run(_status(args, urls, sys.stdout))
    except (LinkError, SigningKeyError) as exc:
        print(f"swarmgcs status: {exc}", file=sys.stderr)
        return 2
