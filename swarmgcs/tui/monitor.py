"""``swarmgcs tui --connect URLS``: watch vehicles in the TUI without flying a mission.

The screens are the same as ``swarmgcs fly --tui``. With no runner there is nothing to
pause, resume or skip, so the commands are the safe ones only: land or RTL all or the
selected vehicles, and disarm vehicles that are on the ground (never forced).
:class:`~swarmgcs.tui.commands.LinkCommands` carries them out with the ground station's
fleet operations, the same calls the runner makes for the same
:class:`~swarmgcs.operator.Request`; ``fly --tui`` switches to it when its mission has ended.
(``LinkCommands`` and ``SAFE_COMMANDS`` live in :mod:`swarmgcs.tui.commands`, which
:mod:`swarmgcs.tui.app` uses too; they are importable from here as well.)

Exit codes: 0 closed by the operator; 2 a malformed connection string.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
from pathlib import Path

from swarmgcs.link.forward import add_out_argument, parse_outs, start_forwarding
from swarmgcs.link.gcs import GroundStation
from swarmgcs.link.signatures import load_key
from swarmgcs.link.urls import parse_urls

from .commands import SAFE_COMMANDS, LinkCommands

__all__ = ["PROG", "SAFE_COMMANDS", "LinkCommands", "add_arguments", "main", "monitor", "run"]

PROG = "swarmgcs tui"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--connect", required=True, metavar="URLS",
                        help="vehicles to watch (comma-separated connection strings)")
    parser.add_argument("--origin", default=None, metavar="LAT,LON,ALT",
                        help="mission frame origin (default: the first vehicle's home)")
    parser.add_argument("--system-id", type=int, default=255,
                        help="our MAVLink system id (default 255, as ArduPilot's MAV_GCS_SYSID)")
    parser.add_argument("--signing-key", type=Path, default=None, metavar="FILE",
                        help="MAVLink 2 signing key file: sign commands, drop unsigned or "
                        "wrongly signed frames (counted per vehicle)")
    add_out_argument(parser)


def run(args: argparse.Namespace) -> int:
    try:
        parse_urls(args.connect)
        if args.out:
            parse_outs(args.out)
        origin = None
        if args.origin:
            lat, lon, alt = (float(x) for x in args.origin.split(","))
            origin = (lat, lon, alt)
        key = load_key(args.signing_key) if args.signing_key is not None else None
    except ValueError as exc:  # SigningKeyError is one too
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 2
    return asyncio.run(
        monitor(
            args.connect, origin=origin, system_id=args.system_id, signing_key=key,
            outs=args.out,
        )
    )  # fmt: skip


async def monitor(urls: str, *, origin=None, system_id: int = 255, headless: bool = False,
                  size: tuple[int, int] | None = None, signing_key: bytes | None = None,
                  outs: list[str] | None = None) -> int:
    from .app import SwarmApp
    from .model import LiveSource

    async with GroundStation(
        urls, origin=origin, system_id=system_id, signing_key=signing_key
    ) as gcs:
        try:
            forward = await start_forwarding(gcs, outs or [])
        except ValueError as exc:
            print(f"{PROG}: {exc}", file=sys.stderr)
            return 2
        source = LiveSource(gcs)
        commands = LinkCommands(gcs, on_event=source.feed.push_runner, clock=source.now)
        app = SwarmApp(source, commands, allowed=commands.allowed)
        async with asyncio.TaskGroup() as tg:
            tg.create_task(commands.run())
            try:
                await app.run_async(headless=headless, size=size)
            finally:
                commands.close()
        armed = int(gcs.table.armed.sum())
        print(f"{PROG}: watched {len(gcs.table)} vehicles; {armed} armed at the end")
        if forward is not None:
            print(f"{PROG}: {forward.describe()}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m swarmgcs.tui.monitor`` (what ``swarmgcs tui`` runs)."""
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    from swarmgcs.tui import monitor as _module  # one copy of the module, not two

    sys.exit(_module.main())
