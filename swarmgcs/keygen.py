"""``swarmgcs keygen FILE``: write a new MAVLink 2 signing key (32 bytes, mode 0600).

    swarmgcs keygen swarm.key                  # 32 random bytes
    swarmgcs keygen swarm.key --passphrase     # SHA-256 of a passphrase, as MAVProxy

The key itself is never printed. With ``--passphrase`` the passphrase is asked twice on a
terminal, or read as the first line of standard input (scripts). The same passphrase gives
the same key as MAVProxy's ``signing setup PASSPHRASE``, so both can share vehicles.

Exit code 0 written; 2 a file that exists (without ``--force``), that cannot be written,
or an empty or mistyped passphrase.
"""

from __future__ import annotations

import argparse
import getpass
import sys
from pathlib import Path

from swarmgcs.link.signatures import SigningKeyError, key_from_passphrase, new_key, write_key

PROG = "swarmgcs keygen"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, help="where to write the key (created, mode 0600)")
    parser.add_argument(
        "--passphrase",
        action="store_true",
        help="derive the key from a passphrase (SHA-256, as MAVProxy) instead of random bytes",
    )
    parser.add_argument("--force", action="store_true", help="replace an existing file")


def _passphrase() -> str:
    if sys.stdin.isatty():
        first = getpass.getpass("passphrase: ")
        if getpass.getpass("again: ") != first:
            raise SigningKeyError("the two passphrases differ")
        text = first
    else:
        text = sys.stdin.readline().rstrip("\r\n")
    if not text:
        raise SigningKeyError("an empty passphrase makes no key")
    return text


def run(args: argparse.Namespace) -> int:
    try:
        key = key_from_passphrase(_passphrase()) if args.passphrase else new_key()
        path = write_key(args.file, key, overwrite=args.force)
    except SigningKeyError as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 2
    how = "from the passphrase" if args.passphrase else "random"
    print(f"{PROG}: wrote a new signing key ({how}) to {path}, readable by you only")
    return 0
