"""The ``swarmgcs`` command: one sub-command per module.

Each sub-command lives in its own module, which exposes
``add_arguments(parser)`` and ``run(args) -> int`` (the exit code). This file only
wires them up, so adding a command never touches the others. ``swarmgcs sitl``
runs the bundled simulator (``python -m sitl``) in its own process, because the
ground station never imports the simulator: they share nothing but the wire.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import signal
import subprocess
import sys

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "fly": ("swarmgcs.fly", "fly a mission (with no vehicles named, on the embedded SITL)"),
    "status": ("swarmgcs.link.status", "connect to vehicles and print a table of what was found"),
    "report": ("swarmgcs.report", "write a flight's figures and print its summary"),
    "tui": ("swarmgcs.tui.monitor", "watch vehicles in the TUI without flying a mission"),
    "keygen": ("swarmgcs.keygen", "write a new MAVLink 2 signing key file"),
    "tune": ("swarmgcs.tune", "identify the vehicles flown in a log; recommend law gains and T"),
    "signing": ("swarmgcs.signing", "signing setup: give vehicles a signing key, confirm each"),
}


FORWARDED_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
"""Signals ``swarmgcs sitl`` passes on to its simulator: a supervisor or a script that
stops it by process id reaches the simulator, which prints its counters and exits."""


def _die_with_parent() -> None:  # pragma: no cover - runs in the child
    """In the child: SIGTERM when the wrapper dies, even by SIGKILL (Linux)."""
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def _run_sitl(argv: list[str]) -> int:
    """``swarmgcs sitl ARGS`` is ``python -m sitl ARGS`` in a child process; SIGINT, SIGTERM
    and SIGHUP sent to this process go to the child, whose exit code is ours."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl", *argv],
        start_new_session=True,  # a terminal's Ctrl-C reaches it once, through us
        preexec_fn=_die_with_parent,
    )

    def forward(signum: int, _frame: object) -> None:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signum)

    previous = {sig: signal.signal(sig, forward) for sig in FORWARDED_SIGNALS}
    try:
        return proc.wait()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _load(module_name: str):
    """Import a command's module, or None while that command is not built yet."""
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name and module_name.startswith(exc.name):
            return None
        raise


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["sitl"]:
        return _run_sitl(argv[1:])
    parser = argparse.ArgumentParser(
        prog="swarmgcs", description="Fly swarms of MAVLink quadrotors into formations."
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.add_parser("sitl", help="run the bundled simulator (see `swarmgcs sitl --help`)")
    modules = {}
    for name, (module_name, help_text) in COMMANDS.items():
        module = _load(module_name)
        if module is None:
            continue
        module.add_arguments(sub.add_parser(name, help=help_text, description=help_text))
        modules[name] = module
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return int(modules[args.command].run(args))
    except KeyboardInterrupt:
        print("swarmgcs: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
