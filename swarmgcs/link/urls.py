"""Connection strings, spelled as pymavlink's mavutil spells them.

``udpin:HOST:PORT``   listen on a UDP port; vehicles send to us, we reply to each sender.
``udpout:HOST:PORT``  send to a vehicle's UDP port; the vehicle replies to our address.
``tcp:HOST:PORT``     connect to a TCP server (ArduPilot SITL listens on 5760 + 10*I).
``/dev/ttyUSB0,57600`` a serial device with its baud rate (``serial:/dev/ttyUSB0:57600`` too).

A port range ``udpout:127.0.0.1:14541-14560`` names twenty connections, one per port.
Several strings may be joined with commas: ``udpout:h:1,udpout:h:2`` (a serial device's
``,BAUD`` is told apart because it is a bare number).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from enum import Enum

__all__ = ["ConnectionURL", "Scheme", "URLError", "parse_url", "parse_urls"]

MAX_RANGE = 10_000
"""Largest number of ports one range may name (a typo guard)."""

DEFAULT_BAUD = 57600


class URLError(ValueError):
    """A connection string that cannot be understood; the message names it."""

    def __init__(self, url: str, reason: str) -> None:
        super().__init__(f"bad connection string {url!r}: {reason}")
        self.url = url
        self.reason = reason


class Scheme(Enum):
    UDPIN = "udpin"
    UDPOUT = "udpout"
    TCP = "tcp"
    SERIAL = "serial"
    MEMORY = "memory"
    """An in-process link (transports.MemoryConnection); never parsed from a string."""


@dataclass(frozen=True, slots=True)
class ConnectionURL:
    """One connection: a socket or a serial device (a port range is expanded first)."""

    scheme: Scheme
    host: str = ""
    """Host name or address (socket schemes); empty for serial."""
    port: int = 0
    """UDP or TCP port (socket schemes); 0 for ``udpin`` means any free port."""
    device: str = ""
    """Serial device path (serial scheme)."""
    baud: int = 0
    """Serial baud rate (serial scheme)."""

    def __str__(self) -> str:
        if self.scheme is Scheme.SERIAL:
            return f"{self.device},{self.baud}"
        if self.scheme is Scheme.MEMORY:
            return f"memory:{self.host}"
        return f"{self.scheme.value}:{self.host}:{self.port}"

    @property
    def is_datagram(self) -> bool:
        return self.scheme in (Scheme.UDPIN, Scheme.UDPOUT)


_SOCKET_RE = re.compile(r"^(udpin|udpout|udp|tcp):(\[[^\]]+\]|[^:\[\]]*):(\d+)(?:-(\d+))?$")


def _port(url: str, text: str, *, allow_zero: bool) -> int:
    port = int(text)
    low = 0 if allow_zero else 1
    if not low <= port <= 65535:
        raise URLError(url, f"port {port} is outside {low}-65535")
    return port


def parse_url(url: str) -> list[ConnectionURL]:
    """Parse one connection string into one connection, or several for a port range.

    Raises URLError (a ValueError) with a one-line message naming the string.
    """
    text = url.strip()
    if not text:
        raise URLError(url, "empty")
    m = _SOCKET_RE.match(text)
    if m:
        kind, host, first, last = m.groups()
        scheme = Scheme.UDPIN if kind == "udp" else Scheme(kind)
        host = host.strip("[]")
        if not host:
            if scheme is Scheme.UDPIN:
                host = "0.0.0.0"
            else:
                raise URLError(url, "missing host")
        allow_zero = scheme is Scheme.UDPIN and last is None
        p0 = _port(url, first, allow_zero=allow_zero)
        if last is None:
            return [ConnectionURL(scheme, host, p0)]
        p1 = _port(url, last, allow_zero=False)
        if p0 == 0 or p1 < p0:
            raise URLError(url, f"port range {p0}-{p1} is empty or reversed")
        if p1 - p0 + 1 > MAX_RANGE:
            raise URLError(url, f"port range names {p1 - p0 + 1} ports (at most {MAX_RANGE})")
        return [ConnectionURL(scheme, host, p) for p in range(p0, p1 + 1)]
    if text.startswith(("udpin:", "udpout:", "udp:", "tcp:")):
        raise URLError(url, "expected SCHEME:HOST:PORT or SCHEME:HOST:FIRST-LAST")
    # serial: "/dev/ttyUSB0,57600", "/dev/ttyUSB0", "serial:/dev/ttyUSB0:57600", "COM3,115200"
    device, baud_text = text, ""
    if text.startswith("serial:"):
        rest = text[len("serial:") :]
        device, sep, baud_text = rest.rpartition(":")
        if not sep:
            device, baud_text = rest, ""
    elif "," in text:
        device, _, baud_text = text.rpartition(",")
    if not (device.startswith("/") or re.fullmatch(r"COM\d+", device, re.IGNORECASE)):
        raise URLError(url, "not udpin:/udpout:/tcp:HOST:PORT nor a serial device path")
    if baud_text and not baud_text.isdigit():
        raise URLError(url, f"baud rate {baud_text!r} is not a number")
    baud = int(baud_text) if baud_text else DEFAULT_BAUD
    if baud <= 0:
        raise URLError(url, "baud rate must be positive")
    return [ConnectionURL(Scheme.SERIAL, device=device, baud=baud)]


def parse_urls(spec: str | list[str] | tuple[str, ...]) -> list[ConnectionURL]:
    """Parse a comma-separated list (or a sequence) of connection strings; ranges expanded.

    A serial device's baud rate after a comma stays with its device.
    """
    items = [spec] if isinstance(spec, str) else list(spec)
    parts: list[str] = []
    for item in items:
        for piece in item.split(","):
            piece = piece.strip()
            if piece.isdigit() and parts and not parts[-1].startswith(("udp", "tcp")):
                parts[-1] = f"{parts[-1]},{piece}"  # the baud rate of the serial device before
            else:
                parts.append(piece)
    out: list[ConnectionURL] = []
    whole = spec if isinstance(spec, str) else ",".join(spec)
    for part in parts:
        if not part:
            raise URLError(whole, "empty entry in the list")
        try:
            out.extend(parse_url(part))
        except URLError as exc:
            if part == whole:
                raise
            raise URLError(whole, f"{part!r}: {exc.reason}") from None
    if not out:
        raise URLError(str(spec), "no connection named")
    return out
