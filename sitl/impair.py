"""Field conditions on the link: loss and bursts, latency and jitter, duplicates, bandwidth.

Every vehicle has two impaired channels, one per direction: ``down`` carries what the
vehicle sends (telemetry, ACKs: vehicle -> ground station) and ``up`` what it is sent
(commands, setpoints: ground station -> vehicle). Each :class:`Channel` works on whole
datagrams (a TCP link: whole writes out, reads in). A datagram offered at time ``t``
(simulated seconds) goes through, in order:

1. **duplication**: with probability ``duplicate`` it is sent twice; each copy goes
   through the steps below on its own (its own queue slot, loss draw and delay);
2. **bandwidth** (``baud`` > 0): a serial radio of ``baud / 10`` bytes/s (8N1: ten
   bits a byte) sends the copies one after the other; a copy waits for the ones
   before it in a queue of at most ``queue_bytes`` bytes, and one that does not fit is
   dropped (a copy offered to an idle radio is always taken, whatever its size);
3. **loss**: a Gilbert-Elliott chain, one step a copy: in the good state nothing is
   lost, in the bad state everything is. :func:`gilbert_elliott` sets its two
   transition probabilities from the mean loss rate ``loss`` and the mean length
   ``loss_burst`` of a run of lost datagrams; a burst of at most ``1 / (1 - loss)``
   (so 1, the default) gives independent losses;
4. **latency and jitter**: the copy arrives ``latency_ms`` plus a jitter draw after it
   left the radio (``uniform``: uniform in +-``jitter_ms``; ``normal``: a normal of
   standard deviation ``jitter_ms``), never earlier than it left. Jitter reorders
   datagrams, unless the channel is ``fifo`` (TCP: a stream keeps its order, a late
   chunk holds up the ones behind it).

:class:`Channel.submit` returns the due times of the copies that get through; it is pure
but for its own random streams, so it is tested without any network. A
:class:`Direction` keeps one channel per vehicle and a heap of what is not yet due; the
server's link hands it each datagram (:meth:`Direction.submit`: how many copies go at
once) and, every tick, takes what fell due (:meth:`Direction.due`). :class:`Impairment`
is the pair of directions.

Each channel draws from its own generators, seeded by ``(seed, direction, vehicle,
step)``: the same ``--seed`` loses the same datagrams of a vehicle whatever the other
vehicles, the other direction or the other impairments do, and nothing here touches the
world's random numbers.

The options: :data:`KEYS` names every setting of a :class:`ChannelSpec` as
``python -m sitl`` spells it (``--loss`` ...), and :func:`parse_link_spec` reads a
``--link-spec`` rule, ``[VEHICLES:][DIRECTION:]KEY=VALUE[,KEY=VALUE...]``, which
:func:`channel_specs` applies over the flat options. This module must not import
swarmgcs.
"""

from __future__ import annotations

import heapq
import itertools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

DOWN = "down"
"""vehicle -> ground station."""
UP = "up"
"""ground station -> vehicle."""
DIRECTIONS = (DOWN, UP)
JITTER_DISTRIBUTIONS = ("uniform", "normal")
BITS_PER_BYTE = 10
"""A serial radio sends 8N1: a start bit, eight data bits and a stop bit per byte."""
DEFAULT_QUEUE_BYTES = 4096
_EPS_S = 1e-9
_SEED_TAG = 0x4C494E4B  # "LINK": the link's streams apart from any other use of --seed
_LOSS, _DELAY, _DUPLICATE = 0, 1, 2


@dataclass(frozen=True)
class ChannelSpec:
    """One direction of one vehicle's link. All zero (the default): a perfect link."""

    loss: float = 0.0
    """Mean fraction of datagrams lost, 0..1."""
    loss_burst: float = 1.0
    """Datagrams: mean length of a run of lost datagrams (>= 1; up to 1 / (1 - loss):
    independent losses)."""
    latency_ms: float = 0.0
    """ms: mean one-way delay."""
    jitter_ms: float = 0.0
    """ms: half-width (uniform) or standard deviation (normal) of the delay's spread."""
    jitter_dist: str = "uniform"
    """``uniform`` or ``normal``."""
    duplicate: float = 0.0
    """Fraction of datagrams sent twice, 0..1."""
    baud: float = 0.0
    """bit/s of a serial radio (baud / 10 bytes/s); 0: no bandwidth limit."""
    queue_bytes: int = DEFAULT_QUEUE_BYTES
    """Bytes that may wait for the radio (with ``baud``); what does not fit is dropped."""

    def __post_init__(self) -> None:
        def finite(name: str, lo: float, hi: float = math.inf) -> None:
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and lo <= v <= hi):
                bound = f"from {lo:g} to {hi:g}" if math.isfinite(hi) else f"{lo:g} or more"
                raise ValueError(f"{_key(name)} must be a number {bound}, not {v!r}")

        finite("loss", 0.0, 1.0)
        finite("loss_burst", 1.0)
        finite("latency_ms", 0.0)
        finite("jitter_ms", 0.0)
        finite("duplicate", 0.0, 1.0)
        finite("baud", 0.0)
        if self.jitter_dist not in JITTER_DISTRIBUTIONS:
            raise ValueError(
                f"jitter-dist must be {' or '.join(JITTER_DISTRIBUTIONS)}, not {self.jitter_dist!r}"
            )
        if not (isinstance(self.queue_bytes, int) and self.queue_bytes >= 1):
            raise ValueError(
                f"queue-bytes must be a whole number of 1 or more, not {self.queue_bytes!r}"
            )

    @property
    def active(self) -> bool:
        """Anything but a perfect link."""
        return bool(
            self.loss > 0
            or self.latency_ms > 0
            or self.jitter_ms > 0
            or self.duplicate > 0
            or self.baud > 0
        )

    def describe(self) -> str:
        """One line for people: only what is set."""
        if not self.active:
            return "perfect"
        out = []
        if self.loss > 0:
            p, r = gilbert_elliott(self.loss, self.loss_burst)
            runs = f"in runs of {self.loss_burst:g}" if p + r < 1.0 - 1e-12 else "independent"
            out.append(f"loss {self.loss:g} {runs}")
        if self.latency_ms > 0 or self.jitter_ms > 0:
            out.append(f"latency {self.latency_ms:g} ms")
        if self.jitter_ms > 0:
            out.append(f"jitter {self.jitter_ms:g} ms {self.jitter_dist}")
        if self.duplicate > 0:
            out.append(f"duplicate {self.duplicate:g}")
        if self.baud > 0:
            out.append(
                f"baud {self.baud:g} ({self.baud / BITS_PER_BYTE:g} B/s, "
                f"queue {self.queue_bytes} B)"
            )
        return ", ".join(out)


KEYS: dict[str, str] = {f.name.replace("_", "-"): str(f.type) for f in fields(ChannelSpec)}
"""Every setting as the command line spells it (``loss-burst``), with its Python type
name: the flat options are ``--KEY`` and a ``--link-spec`` rule takes ``KEY=VALUE``."""
_TYPES = {"float": float, "int": int, "str": str}


def _key(name: str) -> str:
    return name.replace("_", "-")


# ---- the pure pieces -------------------------------------------------------------------------
def effective_burst(loss: float, burst: float) -> float:
    """Datagrams: the mean lost run a chain with ``loss`` and ``burst`` really has.

    Independent losses at rate L have runs of mean 1 / (1 - L); a shorter burst asked
    for (1, the default) is taken as independent losses.
    """
    if loss >= 1.0:
        return math.inf
    return max(burst, 1.0 / (1.0 - loss))


def gilbert_elliott(loss: float, burst: float) -> tuple[float, float]:
    """(p, r): the chance per datagram of good -> bad and of bad -> good.

    Bad loses everything and good nothing, so the stationary loss rate is
    p / (p + r) = ``loss`` and a lost run lasts 1 / r = ``burst`` datagrams on average
    (:func:`effective_burst`: never shorter than independent losses, where p = loss and
    r = 1 - loss).
    """
    if loss <= 0.0:
        return 0.0, 1.0
    if loss >= 1.0:
        return 1.0, 0.0
    r = 1.0 / effective_burst(loss, burst)
    return r * loss / (1.0 - loss), r


class GilbertElliott:
    """The two-state loss chain of one channel; starts in its stationary distribution."""

    def __init__(self, loss: float, burst: float, u0: float) -> None:
        self.p, self.r = gilbert_elliott(loss, burst)
        self.bad = u0 < loss
        """In the bad state (the last datagram was lost)."""

    def step(self, u: float) -> bool:
        """One datagram with uniform draw ``u`` in [0, 1): True if it is lost."""
        self.bad = u >= self.r if self.bad else u < self.p
        return self.bad


def delay_ms(latency_ms: float, jitter_ms: float, dist: str, draw: float) -> float:
    """ms: one datagram's delay. ``draw``: uniform in [0, 1) for ``uniform``, a standard
    normal for ``normal``. Never negative."""
    if dist == "uniform":
        d = latency_ms + jitter_ms * (2.0 * draw - 1.0)
    else:
        d = latency_ms + jitter_ms * draw
    return max(d, 0.0)


class Serializer:
    """A radio of ``bytes_per_s`` sending one datagram after the other, with a FIFO of at
    most ``queue_bytes`` bytes (the one on the air included) waiting for it."""

    def __init__(self, bytes_per_s: float, queue_bytes: int) -> None:
        if not bytes_per_s > 0:
            raise ValueError("a serializer needs a positive rate")
        self.rate = float(bytes_per_s)
        self.queue_bytes = queue_bytes
        self.busy_until = -math.inf
        """s: when the radio has sent everything it took."""

    def backlog(self, now: float) -> float:
        """Bytes taken but not yet sent at ``now``."""
        return max(0.0, (self.busy_until - now) * self.rate)

    def admit(self, now: float, nbytes: int) -> float | None:
        """s: when a datagram of ``nbytes`` offered at ``now`` has been sent; None: dropped."""
        waiting = self.backlog(now)
        if waiting > 1e-6 and waiting + nbytes > self.queue_bytes:
            return None
        self.busy_until = max(now, self.busy_until) + nbytes / self.rate
        return self.busy_until


class _Draws:
    """Numbers from one generator, drawn a block at a time (one numpy call per 1024)."""

    __slots__ = ("_block", "_i", "_next")

    def __init__(self, draw: Callable[[int], np.ndarray]) -> None:
        self._next = draw
        self._block: list[float] = []
        self._i = 0

    def __call__(self) -> float:
        if self._i >= len(self._block):
            self._block = self._next(1024).tolist()
            self._i = 0
        v = self._block[self._i]
        self._i += 1
        return v


def _rng(seed: int, direction: int, row: int, step: int) -> np.random.Generator:
    return np.random.default_rng([_SEED_TAG, seed, direction, row, step])


@dataclass
class ChannelStats:
    """What a channel did (copies: a duplicated datagram counts twice from step 2 on)."""

    datagrams: int = 0
    """Datagrams offered."""
    bytes: int = 0
    """Bytes offered."""
    duplicated: int = 0
    """Datagrams sent twice."""
    queue_drops: int = 0
    """Copies dropped because the radio's queue was full."""
    lost: int = 0
    """Copies lost (the Gilbert-Elliott chain)."""
    delayed: int = 0
    """Copies that waited for a later tick (latency, jitter or the radio's queue)."""
    reordered: int = 0
    """Copies delivered after a copy of a datagram offered later (counted by Direction)."""
    delivered: int = 0
    """Copies delivered (counted by Direction)."""
    delivered_bytes: int = 0


class Channel:
    """One direction of one vehicle's link: :meth:`submit` a datagram, get its due times."""

    def __init__(
        self,
        spec: ChannelSpec,
        *,
        seed: int = 0,
        direction: int = 0,
        row: int = 0,
        fifo: bool = False,
    ) -> None:
        self.spec = spec
        self.fifo = fifo
        self.stats = ChannelStats()
        loss_rng = _rng(seed, direction, row, _LOSS)
        self._loss_u = _Draws(loss_rng.random)
        self.chain = GilbertElliott(spec.loss, spec.loss_burst, self._loss_u())
        delay_rng = _rng(seed, direction, row, _DELAY)
        normal = spec.jitter_dist == "normal"
        self._delay_draw = _Draws(delay_rng.standard_normal if normal else delay_rng.random)
        self._dup_u = _Draws(_rng(seed, direction, row, _DUPLICATE).random)
        self.radio = (
            Serializer(spec.baud / BITS_PER_BYTE, spec.queue_bytes) if spec.baud > 0 else None
        )
        self._last_due = -math.inf

    def submit(self, now: float, nbytes: int) -> list[float]:
        """s: the due times of the copies of a datagram of ``nbytes`` offered at ``now``
        that get through (none: lost or dropped; two: duplicated). In the order sent."""
        spec, st = self.spec, self.stats
        st.datagrams += 1
        st.bytes += nbytes
        copies = 1
        if spec.duplicate > 0 and self._dup_u() < spec.duplicate:
            copies = 2
            st.duplicated += 1
        jittery = spec.latency_ms > 0 or spec.jitter_ms > 0
        out = []
        for _ in range(copies):
            t = now
            if self.radio is not None:
                sent = self.radio.admit(now, nbytes)
                if sent is None:
                    st.queue_drops += 1
                    continue
                t = sent
            if spec.loss > 0 and self.chain.step(self._loss_u()):
                st.lost += 1
                continue
            if jittery:
                draw = self._delay_draw() if spec.jitter_ms > 0 else 0.0
                t += delay_ms(spec.latency_ms, spec.jitter_ms, spec.jitter_dist, draw) * 1e-3
            if self.fifo:
                t = max(t, self._last_due)
                self._last_due = t
            if t > now + _EPS_S:
                st.delayed += 1
            out.append(t)
        return out


# ---- the server's side -------------------------------------------------------------------------
class Direction:
    """One direction of every vehicle's link: a channel per vehicle (None: perfect) and
    the copies not yet due, in a heap by due time."""

    def __init__(
        self, name: str, specs: Sequence[ChannelSpec], *, seed: int = 0, fifo: bool = False
    ) -> None:
        if name not in DIRECTIONS:
            raise ValueError(f"direction {name!r} is not {' or '.join(DIRECTIONS)}")
        self.name = name
        d = DIRECTIONS.index(name)
        self.specs = list(specs)
        self.channels: list[Channel | None] = [
            Channel(s, seed=seed, direction=d, row=i, fifo=fifo) if s.active else None
            for i, s in enumerate(self.specs)
        ]
        self.heap: list[tuple[float, int, int, int, int, Any]] = []
        """(due s, push order, offer number, row, bytes, payload) of every copy not yet due."""
        self._order = itertools.count()
        self._offer = itertools.count()
        self._latest = [-1] * len(self.specs)
        """Per row: the offer number of the latest-offered copy delivered so far."""

    @property
    def active(self) -> bool:
        return any(c is not None for c in self.channels)

    def submit(self, now: float, row: int, payload: Any, nbytes: int) -> int:
        """Offer a datagram of vehicle ``row`` at ``now``: how many copies to deliver at
        once (0, 1 or 2); the later ones wait here for :meth:`due`."""
        ch = self.channels[row]
        if ch is None:
            return 1
        offer = next(self._offer)
        now_count = 0
        for t in ch.submit(now, nbytes):
            if t <= now + _EPS_S:
                now_count += 1
            else:
                heapq.heappush(self.heap, (t, next(self._order), offer, row, nbytes, payload))
        if now_count:  # the newest offer so far: never reordered
            st = ch.stats
            st.delivered += now_count
            st.delivered_bytes += now_count * nbytes
            self._latest[row] = offer
        return now_count

    def due(self, now: float) -> list[tuple[int, Any]]:
        """Every waiting copy due at or before ``now``, in due order: (row, payload)."""
        heap = self.heap
        out: list[tuple[int, Any]] = []
        while heap and heap[0][0] <= now + _EPS_S:
            _t, _o, offer, row, nbytes, payload = heapq.heappop(heap)
            st = self.channels[row].stats
            st.delivered += 1
            st.delivered_bytes += nbytes
            if offer < self._latest[row]:
                st.reordered += 1
            else:
                self._latest[row] = offer
            out.append((row, payload))
        return out

    @property
    def waiting(self) -> int:
        """Copies not yet due."""
        return len(self.heap)

    def totals(self) -> ChannelStats:
        """Every vehicle's counters added up."""
        out = ChannelStats()
        for ch in self.channels:
            if ch is not None:
                for f in fields(ChannelStats):
                    setattr(out, f.name, getattr(out, f.name) + getattr(ch.stats, f.name))
        return out

    def summary(self) -> str:
        """One line of counters for the exit summary."""
        t = self.totals()
        return (
            f"{t.datagrams} datagrams, {t.lost} lost, {t.queue_drops} queue drops, "
            f"{t.duplicated} duplicated, {t.delayed} delayed, {t.reordered} reordered, "
            f"{t.delivered} delivered, {self.waiting} waiting"
        )


@dataclass
class Impairment:
    """Both directions of every vehicle's link."""

    down: Direction
    """vehicle -> ground station."""
    up: Direction
    """ground station -> vehicle."""

    @classmethod
    def build(
        cls,
        down: Sequence[ChannelSpec],
        up: Sequence[ChannelSpec],
        *,
        seed: int = 0,
        fifo: bool = False,
    ) -> Impairment | None:
        """The impairment of these per-vehicle specs; None if every link is perfect."""
        if not any(s.active for s in (*down, *up)):
            return None
        return cls(
            Direction(DOWN, down, seed=seed, fifo=fifo), Direction(UP, up, seed=seed, fifo=fifo)
        )

    def summary_lines(self) -> list[str]:
        return [
            f"link vehicle->gcs (down): {self.down.summary()}",
            f"link gcs->vehicle (up): {self.up.summary()}",
        ]


# ---- the options ----------------------------------------------------------------------------
@dataclass(frozen=True)
class LinkRule:
    """One ``--link-spec``: these settings on these vehicles' links in these directions."""

    vehicles: frozenset[int] | None
    """1-based vehicle numbers (as the start-up lines); None: every vehicle."""
    directions: tuple[str, ...]
    values: Mapping[str, Any] = field(default_factory=dict)
    """ChannelSpec field name -> value."""
    text: str = ""


def parse_vehicles(text: str) -> frozenset[int] | None:
    """``all``, ``3``, ``1-4``, ``2,5-7`` -> 1-based vehicle numbers (None: all)."""
    text = text.strip()
    if text == "all":
        return None
    out: set[int] = set()
    for part in text.split(","):
        lo, sep, hi = part.strip().partition("-")
        try:
            a = int(lo)
            b = int(hi) if sep else a
        except ValueError:
            raise ValueError(f"'{text}' is not a vehicle list such as 3, 1-4 or 2,5-7") from None
        if a < 1 or b < a:
            raise ValueError(f"'{part}' is not a vehicle number or range (from 1)")
        out.update(range(a, b + 1))
    return frozenset(out)


def parse_value(key: str, text: str) -> Any:
    """A setting's value from its text, checked as ChannelSpec checks it."""
    name = key.strip().replace("-", "_")
    kind = KEYS.get(_key(name))
    if kind is None:
        raise ValueError(f"unknown setting '{key}' (known: {', '.join(KEYS)})")
    cast = _TYPES[kind]
    try:
        value = cast(text.strip())
    except ValueError:
        raise ValueError(
            f"{_key(name)}: '{text}' is not {'a whole number' if cast is int else 'a number'}"
        ) from None
    replace(ChannelSpec(), **{name: value})  # raises ValueError if out of range
    return value


def parse_link_spec(text: str) -> LinkRule:
    """``[VEHICLES:][DIRECTION:]KEY=VALUE[,KEY=VALUE...]`` -> a LinkRule (ValueError if bad).

    VEHICLES: ``all`` (the default), ``3``, ``1-4``, ``2,5-7`` (1-based vehicle numbers);
    DIRECTION: ``down`` (vehicle -> GCS), ``up`` (GCS -> vehicle) or ``both`` (the
    default); KEY: one of :data:`KEYS`, underscores or dashes.
    """
    parts = text.split(":")
    settings = parts[-1]
    vehicles: frozenset[int] | None = None
    directions: tuple[str, ...] = DIRECTIONS
    seen_v = seen_d = False
    for p in parts[:-1]:
        p = p.strip()
        if p in (*DIRECTIONS, "both"):
            if seen_d:
                raise ValueError(f"'{text}': two directions")
            seen_d = True
            directions = DIRECTIONS if p == "both" else (p,)
        else:
            if seen_v:
                raise ValueError(f"'{text}': '{p}' is neither a vehicle list nor up/down/both")
            seen_v = True
            vehicles = parse_vehicles(p)
    values: dict[str, Any] = {}
    for item in settings.split(","):
        if not item.strip():
            continue
        key, eq, val = item.partition("=")
        if not eq:
            raise ValueError(f"'{text}': '{item}' is not KEY=VALUE")
        values[key.strip().replace("-", "_")] = parse_value(key, val)
    if not values:
        raise ValueError(f"'{text}' sets nothing (KEY=VALUE[,KEY=VALUE...])")
    return LinkRule(vehicles, directions, values, text)


def channel_specs(
    count: int, base: ChannelSpec, rules: Sequence[LinkRule] = ()
) -> tuple[list[ChannelSpec], list[ChannelSpec]]:
    """(down, up): each vehicle's spec per direction, ``base`` with ``rules`` applied in
    order (a later rule wins). ValueError names a rule whose vehicle does not exist or
    whose settings do not go together."""
    out = {d: [base] * count for d in DIRECTIONS}
    for rule in rules:
        if rule.vehicles is not None:
            extra = sorted(v for v in rule.vehicles if v > count)
            if extra:
                raise ValueError(f"'{rule.text}': no vehicle {extra[0]} (there are {count})")
            rows = sorted(v - 1 for v in rule.vehicles)
        else:
            rows = range(count)
        for d in rule.directions:
            specs = out[d]
            for i in rows:
                try:
                    specs[i] = replace(specs[i], **rule.values)
                except ValueError as exc:
                    raise ValueError(f"'{rule.text}': {exc}") from None
    return out[DOWN], out[UP]
