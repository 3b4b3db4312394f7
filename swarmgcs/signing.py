"""``swarmgcs signing setup``: give vehicles a MAVLink 2 signing key over a trusted link.

    swarmgcs signing setup --key swarm.key --connect udpout:127.0.0.1:14541-14560

For each vehicle heard, SETUP_SIGNING (the key and our signing timestamp) is sent until a
frame from that vehicle arrives correctly signed with the key, which confirms it: MAVLink
has no acknowledgement for SETUP_SIGNING. Resends back off as commands do, within
``--budget`` seconds. ArduPilot stores the key and refuses while armed ("Won't setup signing
when armed"); a vehicle that already signs with another key drops our unsigned-to-it
message, so it is reported with the frames we saw from it. ``--clear`` sends the all-zero
key (signed with ``--key``), which turns signing off, confirmed by an unsigned frame.

Do it over a link nobody else can hear (USB, a cable, loopback): the key crosses it in clear.
Exit code 0 every vehicle confirmed; 1 some did not (named with why); 2 bad input.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mav

from swarmgcs.ids import compact_ids, grouped_lines
from swarmgcs.link.commands import LinkError
from swarmgcs.link.gcs import GroundStation
from swarmgcs.link.signatures import KEY_BYTES, SigningKeyError, load_key
from swarmgcs.link.urls import URLError, parse_urls

PROG = "swarmgcs signing"
FIRST_WAIT_S = 1.5
"""s: the first wait for a signed frame (vehicles send HEARTBEAT at 1 Hz at least)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    setup = sub.add_parser("setup", help="push a signing key to vehicles and confirm each")
    setup.add_argument("--key", type=Path, required=True, metavar="FILE", help="the key file")
    setup.add_argument(
        "--connect", "-c", action="append", required=True, metavar="URL[,URL...]",
        help="vehicles to set up (as swarmgcs status --connect)",
    )  # fmt: skip
    setup.add_argument("--count", type=int, default=None, help="vehicles to wait for")
    setup.add_argument(
        "--wait", type=float, default=5.0, metavar="S", help="seconds to listen for vehicles"
    )
    setup.add_argument(
        "--budget", type=float, default=20.0, metavar="S", help="seconds per vehicle (20)"
    )
    setup.add_argument(
        "--system-id", type=int, default=255, help="our MAVLink system id (default 255)"
    )
    setup.add_argument(
        "--clear", action="store_true", help="send the all-zero key: turn signing off"
    )


async def _confirm(
    gcs: GroundStation, sysid: int, key: bytes, budget: float, clear: bool = False
) -> str | None:
    """Send SETUP_SIGNING to one vehicle until a frame of it arrives signed with our key
    (with ``clear``: the all-zero key, until a frame arrives unsigned). None: confirmed;
    else why not. SETUP_SIGNING itself goes out signed with our key, so a vehicle that
    already has it takes it (ArduPilot drops unsigned messages once it signs)."""
    codec = gcs.codec_of(sysid >> 8)
    compid = int(gcs.table.compid[gcs.table.row_of(sysid)])

    def seen() -> int:
        st = codec.stats(sysid & 0xFF, compid)
        return st.unsigned if clear else st.signed

    bad0 = codec.stats(sysid & 0xFF, compid).bad_signature
    secret = [0] * KEY_BYTES if clear else list(key)
    start = gcs.now()
    wait = FIRST_WAIT_S
    attempts = 0
    while gcs.now() - start < budget:
        before = seen()
        stamp = 0 if clear else codec.mav.signing.timestamp
        gcs.send(sysid, mav.MAVLink_setup_signing_message(sysid & 0xFF, compid, secret, stamp))
        attempts += 1
        if await gcs.wait_until(
            lambda b=before: seen() > b, min(wait, budget - (gcs.now() - start))
        ):
            return None
        wait *= 1.5
    what = "unsigned" if clear else "signed with the key"
    why = f"no frame {what} after {attempts} SETUP_SIGNING in {budget:g} s"
    texts = gcs.texts_since(sysid, start)
    if texts:
        why += f" ({texts[-1]})"
    elif codec.stats(sysid & 0xFF, compid).bad_signature > bad0:
        why += " (it signs with another key: clear that one first)"
    return why


async def _setup(args: argparse.Namespace, urls, key: bytes) -> int:
    gcs = GroundStation(
        urls,
        system_id=args.system_id,
        signing_key=key,
        require_signed=False,
        request_streams=False,
    )
    async with gcs:
        try:
            await gcs.wait_for_vehicles(args.count, timeout=args.wait)
        except TimeoutError as exc:
            print(f"{PROG}: warning: {exc}", file=sys.stderr)
        ids = gcs.sysids()
        if not ids:
            print(f"{PROG}: no vehicle answered on {', '.join(args.connect)}", file=sys.stderr)
            return 1
        results = await asyncio.gather(
            *(_confirm(gcs, s, key, args.budget, args.clear) for s in ids)
        )
    failed = {s: why for s, why in zip(ids, results, strict=True) if why is not None}
    done = [s for s in ids if s not in failed]
    if done:
        how = "no longer sign (cleared)" if args.clear else "sign with the key (confirmed)"
        print(f"{PROG}: vehicles {compact_ids(done)} {how}")
    if failed:
        print(f"{PROG}: not set up: {grouped_lines(failed)}", file=sys.stderr)
        return 1
    return 0


def run(args: argparse.Namespace) -> int:
    try:
        urls = parse_urls(args.connect)
        key = load_key(args.key)
    except (URLError, SigningKeyError) as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 2
    try:
        return asyncio.run(_setup(args, urls, key))
    except LinkError as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 2
