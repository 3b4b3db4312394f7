"""Field conditions in the bundled SITL (issue 12): link impairments, the reported
position's error, the truth log. Measured, not just run.

The impairment model is driven directly (:mod:`sitl.impair`: tens of thousands of
datagrams in well under a second); the server's links are driven in process over
loopback sockets, ticked by hand (no wall clock), like ``test_sitl_vehicle``'s Rig; the
GPS error and the truth log on a Fleet with an in-memory link. Nothing here is slow.
"""

from __future__ import annotations

import math
import socket

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from pyproj import Geod

from sitl import cli, impair
from sitl.geodesy import LocalTangentPlane
from sitl.gpserror import Glitch, PositionError, Wander, wander_step
from sitl.impair import Channel, ChannelSpec, Direction, Impairment, Serializer
from sitl.modes import Mode
from sitl.params import load_airframe
from sitl.server import (
    Link,
    LinkStats,
    Server,
    SharedPort,
    TcpVehiclePorts,
    VehiclePorts,
    parse_datagram,
    parse_stream,
)
from sitl.truthlog import HEADER, TruthLog
from sitl.vehicle import Fleet
from sitl.world import World

M = mavlink
HOME = (-35.363262, 149.165237, 584.0)
FRAME = load_airframe("f450")
WGS84 = Geod(ellps="WGS84")


def offered(spec: ChannelSpec, n: int, *, every_s: float = 0.01, nbytes: int = 100, **kw):
    """Offer n datagrams, one every ``every_s``: (offer times, list of due-time lists)."""
    ch = Channel(spec, **kw)
    times = np.arange(n) * every_s
    return ch, times, [ch.submit(float(t), nbytes) for t in times]


def runs_of(mask: np.ndarray) -> np.ndarray:
    """Lengths of the runs of True in a boolean array."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.diff(m)
    return np.flatnonzero(d == -1) - np.flatnonzero(d == 1)


# ---- loss -------------------------------------------------------------------------------------
def test_gilbert_elliott_from_rate_and_burst():
    p, r = impair.gilbert_elliott(0.1, 5.0)
    assert r == pytest.approx(0.2) and p / (p + r) == pytest.approx(0.1)
    # a burst up to that of independent losses (1 / (1 - L)) is independent: p = L, r = 1 - L
    for burst in (1.0, 1.05, 1.0 / 0.9):
        assert impair.gilbert_elliott(0.1, burst) == pytest.approx((0.1, 0.9))
    assert impair.gilbert_elliott(0.0, 7.0) == (0.0, 1.0)
    assert impair.gilbert_elliott(1.0, 7.0) == (1.0, 0.0)


@pytest.mark.parametrize("loss", [0.02, 0.1, 0.3])
def test_independent_loss_rate_and_no_memory(loss):
    n = 20_000
    ch, _, dues = offered(ChannelSpec(loss=loss), n)
    lost = np.array([not d for d in dues])
    sigma = math.sqrt(loss * (1 - loss) / n)
    assert abs(lost.mean() - loss) < 4 * sigma
    assert ch.stats.lost == lost.sum() and ch.stats.datagrams == n
    # independent: a loss after a loss is no likelier than any loss
    after = lost[1:][lost[:-1]]
    assert abs(after.mean() - loss) < 4 * math.sqrt(loss * (1 - loss) / after.size)
    # runs of independent losses average 1 / (1 - L)
    assert runs_of(lost).mean() == pytest.approx(1 / (1 - loss), rel=0.1)


@pytest.mark.parametrize(("loss", "burst"), [(0.1, 5.0), (0.05, 20.0), (0.3, 3.0)])
def test_bursty_loss_rate_and_mean_burst_length(loss, burst):
    n = 60_000
    _, _, dues = offered(ChannelSpec(loss=loss, loss_burst=burst), n, seed=7)
    lost = np.array([not d for d in dues])
    p, r = impair.gilbert_elliott(loss, burst)
    rho = 1 - p - r  # lag-1 correlation of the chain: the rate's variance grows by (1+rho)/(1-rho)
    sigma = math.sqrt(loss * (1 - loss) / n * (1 + rho) / (1 - rho))
    assert abs(lost.mean() - loss) < 4 * sigma
    runs = runs_of(lost)
    # run lengths are geometric with mean 1/r: standard deviation sqrt(1 - r) / r
    se = math.sqrt(1 - r) / r / math.sqrt(runs.size)
    assert abs(runs.mean() - burst) < 4 * se
    assert runs.max() > 2 * burst  # bursts, not a fixed length


def test_loss_of_one_loses_everything_and_zero_is_a_perfect_link():
    _, _, dues = offered(ChannelSpec(loss=1.0), 1000)
    assert not any(dues)
    assert not ChannelSpec().active and not ChannelSpec(loss_burst=9, queue_bytes=10).active
    assert Impairment.build([ChannelSpec()] * 3, [ChannelSpec()] * 3) is None


# ---- latency and jitter ------------------------------------------------------------------------
def test_latency_without_jitter_is_exact_and_keeps_the_order():
    _, times, dues = offered(ChannelSpec(latency_ms=120.0), 500)
    delay = np.array([d[0] for d in dues]) - times
    assert np.allclose(delay, 0.120)
    assert np.all(np.diff([d[0] for d in dues]) > 0)


@pytest.mark.parametrize("dist", ["uniform", "normal"])
def test_jitter_distribution_and_reordering(dist):
    n = 20_000
    ch, times, dues = offered(
        ChannelSpec(latency_ms=100.0, jitter_ms=30.0, jitter_dist=dist), n, seed=3
    )
    due = np.array([d[0] for d in dues])
    delay_ms = (due - times) * 1e3
    if dist == "uniform":
        assert delay_ms.min() >= 70.0 - 1e-9 and delay_ms.max() <= 130.0 + 1e-9
        spread = 30.0 / math.sqrt(3.0)  # uniform on +-30 ms
    else:
        spread = 30.0
        assert delay_ms.min() >= 0.0
        assert np.mean(np.abs(delay_ms - 100.0) > 60.0) == pytest.approx(0.0455, abs=0.01)
    assert delay_ms.mean() == pytest.approx(100.0, abs=4 * spread / math.sqrt(n))
    assert delay_ms.std() == pytest.approx(spread, rel=0.03)
    # sent every 10 ms with a 60 ms spread: many arrive before one sent earlier
    order = np.argsort(due, kind="stable")
    overtaken = np.sum(order[1:] < order[:-1])
    assert overtaken > n / 10
    assert ch.stats.delayed == n - np.sum(delay_ms == 0.0)  # a normal's far tail is clipped at 0


def test_jitter_never_pushes_the_delay_below_zero():
    _, times, dues = offered(ChannelSpec(latency_ms=5.0, jitter_ms=20.0), 5000)
    assert min(d[0] - t for d, t in zip(dues, times, strict=True)) >= 0.0


def test_a_fifo_channel_delays_but_never_reorders():
    _, times, dues = offered(ChannelSpec(latency_ms=100.0, jitter_ms=30.0), 5000, fifo=True)
    due = np.array([d[0] for d in dues])
    assert np.all(np.diff(due) >= 0) and np.all(due - times >= 0.070 - 1e-9)


# ---- duplication --------------------------------------------------------------------------------
def test_duplication_rate():
    n = 20_000
    ch, _, dues = offered(ChannelSpec(duplicate=0.05, latency_ms=50, jitter_ms=20), n, seed=11)
    copies = np.array([len(d) for d in dues])
    assert set(copies.tolist()) == {1, 2}
    assert abs((copies == 2).mean() - 0.05) < 4 * math.sqrt(0.05 * 0.95 / n)
    assert ch.stats.duplicated == (copies == 2).sum()
    # each copy has its own delay
    twice = [d for d in dues if len(d) == 2]
    assert np.mean([abs(a - b) > 1e-6 for a, b in twice]) > 0.9


# ---- bandwidth -----------------------------------------------------------------------------------
def test_serializer_sends_at_the_rate_and_bounds_its_queue():
    s = Serializer(1000.0, 300)
    assert s.admit(0.0, 100) == pytest.approx(0.1)
    assert s.admit(0.0, 100) == pytest.approx(0.2)  # 100 waiting + 100 <= 300
    assert s.admit(0.0, 100) == pytest.approx(0.3)  # 200 + 100 <= 300
    assert s.admit(0.0, 100) is None  # 300 + 100 > 300: dropped
    assert s.admit(0.25, 100) == pytest.approx(0.4)  # 50 waiting
    assert Serializer(1000.0, 10).admit(5.0, 500) == pytest.approx(5.5)  # idle: always taken


def test_bandwidth_limit_57600_baud():
    # 100-byte datagrams every 10 ms (10 kB/s) into a 57600 baud radio (5760 B/s) for 30 s
    n, size = 3000, 100
    ch, times, dues = offered(ChannelSpec(baud=57600), n, nbytes=size)
    due = np.array([d[0] for d in dues if d])
    rate = 57600 / 10
    # bytes delivered in any one-second window never exceed the radio's rate (+ one datagram)
    t = np.sort(due)
    window = np.searchsorted(t, t + 1.0, side="right") - np.arange(t.size)
    assert window.max() * size <= rate + size
    assert due.size * size / (t[-1] - t[0]) == pytest.approx(rate, rel=0.02)
    # what did not fit in the queue was dropped, and counted
    assert ch.stats.queue_drops == n - due.size
    assert ch.stats.queue_drops == pytest.approx(n - 30 * rate / size, rel=0.05)
    # nothing waits longer than the queue takes to drain
    waited = np.array([d[0] - t0 for d, t0 in zip(dues, times, strict=True) if d])
    assert waited.max() <= impair.DEFAULT_QUEUE_BYTES / rate + 1e-9


# ---- seeds ---------------------------------------------------------------------------------------
def test_seeded_reproducible_and_the_loss_pattern_does_not_depend_on_the_rest():
    spec = ChannelSpec(loss=0.2, loss_burst=3, latency_ms=40, jitter_ms=10, duplicate=0.1)
    _, _, a = offered(spec, 2000, seed=5, row=2)
    _, _, b = offered(spec, 2000, seed=5, row=2)
    _, _, c = offered(spec, 2000, seed=6, row=2)
    _, _, d = offered(spec, 2000, seed=5, row=3)
    assert a == b and a != c and a != d
    lost = [not x for x in offered(ChannelSpec(loss=0.2, loss_burst=3), 2000, seed=5)[2]]
    lost_jittery = [
        not x for x in offered(ChannelSpec(loss=0.2, loss_burst=3, jitter_ms=50), 2000, seed=5)[2]
    ]
    assert lost == lost_jittery


def test_direction_heap_releases_at_the_first_tick_at_or_after_due():
    d = Direction("down", [ChannelSpec(latency_ms=25.0), ChannelSpec()])
    assert d.submit(0.0, 0, b"a", 1) == 0  # waits
    assert d.submit(0.0, 1, b"b", 1) == 1  # a perfect row goes at once
    assert d.due(0.02) == [] and d.waiting == 1
    assert d.due(0.03) == [(0, b"a")] and d.waiting == 0
    st = d.totals()
    assert (st.datagrams, st.delayed, st.delivered) == (1, 1, 1)


# ---- the options ---------------------------------------------------------------------------------
def test_link_spec_grammar():
    r = impair.parse_link_spec("2,5-7:down:loss=0.1,loss_burst=3")
    assert r.vehicles == {2, 5, 6, 7} and r.directions == ("down",)
    assert r.values == {"loss": 0.1, "loss_burst": 3.0}
    r = impair.parse_link_spec("latency-ms=100,jitter-dist=normal,queue-bytes=900")
    assert r.vehicles is None and r.directions == ("down", "up")
    assert r.values == {"latency_ms": 100.0, "jitter_dist": "normal", "queue_bytes": 900}
    assert impair.parse_link_spec("up:all:baud=57600").directions == ("up",)
    for bad in (
        "x:loss=0.1",
        "loss=2",
        "down:up:loss=0.1",
        "foo=1",
        "queue-bytes=1.5",
        "3:",
        "loss-burst=0.5",
        "jitter-dist=pareto",
        "0:loss=0.1",
    ):
        with pytest.raises(ValueError):
            impair.parse_link_spec(bad)


def test_link_specs_per_vehicle_and_direction():
    base = ChannelSpec(loss=0.05)
    rules = [
        impair.parse_link_spec(t) for t in ("down:latency-ms=100", "3:loss=0.5", "3:up:loss=0")
    ]
    down, up = impair.channel_specs(4, base, rules)
    assert [s.loss for s in down] == [0.05, 0.05, 0.5, 0.05]
    assert [s.loss for s in up] == [0.05, 0.05, 0.0, 0.05]
    assert all(s.latency_ms == 100 for s in down) and all(s.latency_ms == 0 for s in up)
    with pytest.raises(ValueError, match="no vehicle 5"):
        impair.channel_specs(4, base, [impair.parse_link_spec("5:loss=0.1")])


def test_cli_options_build_the_field_conditions():
    p = cli.build_parser()
    args = p.parse_args(["--count", "4"])
    assert cli.field_conditions(args, 4) == (None, None)  # off by default: nothing changes
    args = p.parse_args(
        [
            "--count",
            "4",
            "--loss",
            "0.1",
            "--loss-burst",
            "4",
            "--baud",
            "57600",
            "--link-spec",
            "2-3:down:latency-ms=50,jitter-ms=10",
            "--link-spec",
            "4:up:loss=0",
            "--gps-wander",
            "1.5",
            "--gps-white",
            "0.2",
            "--gps-glitch",
            "3:20:23:200,0,0",
            "--gps-glitch",
            "all:1:2:0,5,0",
            "--seed",
            "9",
        ]
    )
    imp, pe = cli.field_conditions(args, 4)
    assert [s.latency_ms for s in imp.down.specs] == [0, 50, 50, 0]
    assert [s.loss for s in imp.up.specs] == [0.1, 0.1, 0.1, 0.0]
    assert imp.down.specs[0] == ChannelSpec(loss=0.1, loss_burst=4.0, baud=57600.0)
    assert pe.wander == Wander(1.5, 60.0, 0.2)
    assert pe.glitches[0] == Glitch(frozenset({3}), 20.0, 23.0, 200.0, 0.0, 0.0)
    assert pe.glitches[1].vehicles is None
    for bad in (
        ["--loss", "1.5"],
        ["--loss-burst", "0.5"],
        ["--link-spec", "bogus"],
        ["--gps-glitch", "3:23:20:1,0,0"],
        ["--queue-bytes", "0"],
    ):
        with pytest.raises(cli.UsageError):
            p.parse_args(["--count", "4", *bad])
    with pytest.raises(cli.UsageError, match="no vehicle 7"):
        cli.field_conditions(p.parse_args(["--count", "4", "--link-spec", "7:loss=0.1"]), 4)
    with pytest.raises(cli.UsageError, match="no vehicle 5"):
        cli.field_conditions(p.parse_args(["--count", "4", "--gps-glitch", "5:1:2:1,1,1"]), 4)


def test_help_names_every_option():
    text = cli.build_parser().format_help()
    for opt in (
        "--loss",
        "--loss-burst",
        "--latency-ms",
        "--jitter-ms",
        "--jitter-dist",
        "--duplicate",
        "--baud",
        "--queue-bytes",
        "--link-spec",
        "--gps-wander",
        "--gps-wander-tau",
        "--gps-white",
        "--gps-glitch",
        "--truth-log",
    ):
        assert opt + " " in text
    for key in impair.KEYS:  # every --link-spec key is an option of the same name
        assert f"--{key} " in text


# ---- the server's links, in process --------------------------------------------------------------
def fleet(n: int = 1, seed: int = 0) -> Fleet:
    pos = np.column_stack([np.arange(n) * 10.0, np.zeros(n), np.zeros(n)])
    world = World(FRAME, pos, np.full(n, np.pi / 2), rng=np.random.default_rng(seed))
    return Fleet(world, LocalTangentPlane(*HOME), list(range(1, n + 1)))


class Gcs:
    """A loopback UDP ground station: sends to one address, decodes what comes back."""

    def __init__(self) -> None:
        self.bytes = 0
        """Bytes of every datagram received."""
        self.largest = 0
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.enc = M.MAVLink(None, srcSystem=255, srcComponent=190)
        self.parser = M.MAVLink(None)
        self.parser.robust_parsing = True

    @property
    def address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def send(self, to, msg) -> None:
        self.sock.sendto(msg.pack(self.enc), to)

    def drain(self) -> list:
        """The messages of every datagram waiting."""
        out = []
        while True:
            try:
                data = self.sock.recv(65535)
            except BlockingIOError:
                return out
            self.bytes += len(data)
            self.largest = max(self.largest, len(data))
            msgs, bad = parse_datagram(self.parser, data)
            assert bad == 0
            out += msgs

    def close(self) -> None:
        self.sock.close()


def vehicle_ports(f: Fleet, *specs: ChannelSpec, up=None, seed: int = 0) -> VehiclePorts:
    link = VehiclePorts(f, "127.0.0.1", 0)  # one vehicle on a free port
    link.impair = Impairment.build(list(specs), list(up or [ChannelSpec()]), seed=seed)
    return link


def test_server_downlink_loss_latency_jitter_over_udp():
    f = fleet()
    link = vehicle_ports(f, ChannelSpec(loss=0.2, latency_ms=100, jitter_ms=30), seed=1)
    srv, gcs = Server(f, link), Gcs()
    try:
        # GLOBAL_POSITION_INT at 50 Hz: a datagram every 20 ms, jittered by +-30 ms
        gcs.send(
            link.socks[0].getsockname(),
            gcs.enc.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_POSITION, 50, 1),
        )
        link.read(link.socks[0].fileno())
        late, stamps = [], []
        for _ in range(1000):  # 10 s simulated
            srv.tick()
            for m in gcs.drain():
                if m.get_type() == "GLOBAL_POSITION_INT":
                    stamps.append(m.time_boot_ms)
                    late.append(f.world.time_s * 1e3 - m.time_boot_ms)
        st = link.impair.down.totals()
        assert st.datagrams == link.stats.datagrams_out + st.lost + link.impair.down.waiting
        assert st.lost / st.datagrams == pytest.approx(0.2, abs=0.03)
        late = np.array(late)
        # released at the first 10 ms tick at or after due: the delay, up to a tick later
        # (time_boot_ms is truncated to the ms: up to 1 ms more)
        assert late.min() >= 70 - 1e-6 and late.max() <= 141 + 1e-6
        assert late.mean() == pytest.approx(105, abs=4)
        assert np.sum(np.diff(stamps) < 0) > 0  # jitter reordered them
        assert st.reordered > 0
    finally:
        link.close()
        gcs.close()


def test_server_uplink_latency_and_loss_over_udp():
    f = fleet()
    link = vehicle_ports(f, ChannelSpec(), up=[ChannelSpec(latency_ms=200, loss=0.25)], seed=2)
    srv, gcs = Server(f, link), Gcs()
    sim_addr = link.socks[0].getsockname()
    fd = link.socks[0].fileno()
    try:
        sent, answered = {}, {}
        for k in range(1, 801):  # a TIMESYNC request every tick; the answer echoes ts1 = k
            gcs.send(sim_addr, gcs.enc.timesync_encode(0, k))
            link.read(fd)
            sent[k] = f.world.time_s
            srv.tick()
            for m in gcs.drain():
                if m.get_type() == "TIMESYNC":
                    answered[m.ts1] = f.world.time_s
        for _ in range(30):
            srv.tick()
            answered.update(
                {m.ts1: f.world.time_s for m in gcs.drain() if m.get_type() == "TIMESYNC"}
            )
        st = link.impair.up.totals()
        assert st.datagrams == 800 and st.lost + len(answered) == 800
        assert 1 - len(answered) / 800 == pytest.approx(0.25, abs=0.05)
        # handled at the first tick at or after 200 ms (the answer goes out in that tick)
        waits = np.array([answered[k] - sent[k] for k in answered])
        assert waits == pytest.approx(np.full(waits.size, 0.20), abs=1e-6)
        assert f.counters["rx_messages"][0] == len(answered)
    finally:
        link.close()
        gcs.close()


def test_server_bandwidth_limit_over_udp():
    f = fleet()
    # raise every stream to 20 Hz: far more than 9600 baud (960 B/s) carries
    link = vehicle_ports(f, ChannelSpec(baud=9600, queue_bytes=2000))
    srv, gcs = Server(f, link), Gcs()
    try:
        gcs.send(
            link.socks[0].getsockname(),
            gcs.enc.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_ALL, 20, 1),
        )
        link.read(link.socks[0].fileno())
        per_second = []
        for _ in range(10):
            before = gcs.bytes
            for _ in range(100):
                srv.tick()
                gcs.drain()
            per_second.append(gcs.bytes - before)
        st = link.impair.down.totals()
        assert st.queue_drops > 0
        assert max(per_second) <= 960 + gcs.largest  # at most one datagram over the rate
        assert np.mean(per_second[2:]) == pytest.approx(960, rel=0.1)
        assert link.stats.bytes_out == st.delivered_bytes
    finally:
        link.close()
        gcs.close()


def test_shared_port_impairs_each_vehicle_on_its_own():
    f = fleet(3)
    gcs = Gcs()
    link = SharedPort(f, f"udpout:127.0.0.1:{gcs.address[1]}")
    rules = [impair.parse_link_spec("2:down:loss=1"), impair.parse_link_spec("3:duplicate=1")]
    down, up = impair.channel_specs(3, ChannelSpec(), rules)
    link.impair = Impairment.build(down, up)
    srv = Server(f, link)
    try:
        seen = {1: 0, 2: 0, 3: 0}
        for _ in range(190):  # 1.9 s: every vehicle's stream phase sends as many messages
            srv.tick()
            for m in gcs.drain():
                seen[m.get_srcSystem()] += 1
        assert seen[2] == 0 and seen[1] > 0 and seen[3] == 2 * seen[1]
        # a broadcast reaches each vehicle through its own uplink: vehicle 3 twice
        gcs.send(("127.0.0.1", link.sock.getsockname()[1]), gcs.enc.heartbeat_encode(6, 8, 0, 0, 0))
        link.read(link.sock.fileno())
        assert f.counters["rx_messages"].tolist() == [1, 1, 2]
    finally:
        link.close()
        gcs.close()


def test_tcp_link_is_delayed_in_order_and_stays_whole_frames():
    f = fleet()
    link = TcpVehiclePorts(f, "127.0.0.1", 0)
    link.impair = Impairment.build(
        [ChannelSpec(latency_ms=80, jitter_ms=40)], [ChannelSpec()], fifo=True
    )
    srv = Server(f, link)
    client = socket.create_connection(link.listeners[0].getsockname())
    client.setblocking(False)
    parser = M.MAVLink(None)
    parser.robust_parsing = True
    try:
        link.read(link.listeners[0].fileno())
        assert link.clients[0] is not None
        stamps = []
        for _ in range(1000):
            srv.tick()
            try:
                data = client.recv(1 << 20)
            except BlockingIOError:
                continue
            msgs, bad = parse_stream(parser, data)
            assert bad == 0
            stamps += [m.time_boot_ms for m in msgs if m.get_type() == "GLOBAL_POSITION_INT"]
        assert len(stamps) > 30 and np.all(np.diff(stamps) > 0)
        assert link.impair.down.totals().reordered == 0
    finally:
        client.close()
        link.close()


# ---- the reported position -----------------------------------------------------------------------
class MemoryLink(Link):
    """Every frame the vehicles send, decoded, with the simulated time it was sent at."""

    def __init__(self, f: Fleet) -> None:
        self.fleet = f
        self.stats = LinkStats()
        self.parser = M.MAVLink(None)
        self.received: list[tuple[float, int, object]] = []

    def flush(self) -> None:
        for i in self.fleet.dirty:
            for fr in self.fleet.outbox[i].frames:
                msgs, _ = parse_datagram(self.parser, fr)
                self.received += [(self.fleet.world.time_s, i, m) for m in msgs]
            self.fleet.outbox[i].frames.clear()
        self.fleet.dirty.clear()

    def close(self) -> None:
        pass


def rig(n: int = 3, error: PositionError | None = None):
    f = fleet(n)
    f.telemetry.position_error = error
    link = MemoryLink(f)
    return f, link, Server(f, link)


def reported_offsets(f: Fleet, link: MemoryLink, kind: str, truth: dict) -> list:
    """(t, row, east, north, up) of every ``kind`` message: reported minus true position."""
    out = []
    for t, i, m in link.received:
        if m.get_type() != kind:
            continue
        alt = m.alt * 1e-3
        enu = f.ltp.geodetic_to_enu(
            np.array([m.lat * 1e-7]), np.array([m.lon * 1e-7]), np.array([alt])
        )[0]
        out.append((t, i, *(enu - truth[round(t, 6)][i])))
    return out


def test_gps_glitch_moves_the_reported_position_only_in_its_window():
    glitch = Glitch.parse("2:1:2.5:200,-30,5")
    f, link, srv = rig(3, PositionError(3, glitches=[glitch]))
    truth = {}
    srv.after_tick.append(lambda t: truth.__setitem__(round(t, 6), f.world.position_enu.copy()))
    for _ in range(400):
        srv.tick()
    for kind in ("GLOBAL_POSITION_INT", "GPS_RAW_INT"):
        rows = reported_offsets(f, link, kind, truth)
        assert len(rows) > 20
        for t, i, e, n, u in rows:
            on = i == 1 and 1.0 <= t < 2.5
            want = (-30.0, 200.0, 5.0) if on else (0.0, 0.0, 0.0)
            assert (e, n, u) == pytest.approx(want, abs=0.02), (kind, t, i)
        assert any(i == 1 and 1.0 <= t < 2.5 for t, i, *_ in rows)
    # an independent geodesy: the reported point is 202.2 m from the truth, bearing north-west
    t, i, m = next(
        x
        for x in link.received
        if x[1] == 1 and x[0] >= 1.0 and x[2].get_type() == "GLOBAL_POSITION_INT"
    )
    lat0, lon0, _ = f.ltp.enu_to_geodetic(truth[round(t, 6)][1][None, :])
    az, _, dist = WGS84.inv(lon0[0], lat0[0], m.lon * 1e-7, m.lat * 1e-7)
    assert dist == pytest.approx(math.hypot(200, 30), abs=0.03)
    assert az == pytest.approx(-math.degrees(math.atan2(30, 200)), abs=0.01)
    # and LOCAL_POSITION_NED, the same estimate
    local = [(t, m) for t, i, m in link.received if i == 1 and m.get_type() == "LOCAL_POSITION_NED"]
    inside = [m for t, m in local if 1.0 <= t < 2.5]
    assert inside and all(m.x == pytest.approx(200.0, abs=1e-3) for m in inside)
    assert all(m.x == pytest.approx(0.0, abs=1e-3) for t, m in local if t < 1.0 or t >= 2.5)


def test_the_truth_does_not_move():
    def fly(error):
        f, link, srv = rig(2, error)
        assert f.set_mode(0, Mode.GUIDED)
        assert f.arm(0, force=True) == M.MAV_RESULT_ACCEPTED
        assert f.takeoff(0, 5.0) == M.MAV_RESULT_ACCEPTED
        for _ in range(200):
            srv.tick()
        return f.world.state.copy(), link.received

    plain, sent_plain = fly(None)
    error = PositionError(
        2, wander=Wander(3.0, 10.0, 0.5), glitches=[Glitch.parse("all:0.5:2:100,100,10")], seed=4
    )
    moved, sent_moved = fly(error)
    assert plain[0, 2] > 1.0  # it flew
    assert np.array_equal(plain, moved)
    pos = [m for _t, _i, m in sent_moved if m.get_type() == "GLOBAL_POSITION_INT"]
    pos0 = [m for _t, _i, m in sent_plain if m.get_type() == "GLOBAL_POSITION_INT"]
    assert len(pos) == len(pos0) and any(a.lat != b.lat for a, b in zip(pos, pos0, strict=True))


def test_wander_has_the_asked_standard_deviation_and_correlation_time():
    n, sigma, tau = 4000, 2.0, 30.0
    pe = PositionError(n, wander=Wander(sigma, tau), seed=1)
    first = pe.offset_enu(0.0).copy()
    assert first[:, :2].std() == pytest.approx(sigma, rel=0.03)
    assert np.all(first[:, 2] == 0.0)  # the height does not wander
    for k in range(1, 121):  # 30 s in steps of 0.25 s
        now = pe.offset_enu(k * 0.25)
    assert now[:, :2].std() == pytest.approx(sigma, rel=0.03)
    corr = np.corrcoef(first[:, 0], now[:, 0])[0, 1]
    assert corr == pytest.approx(math.exp(-1.0), abs=0.05)  # one tau apart
    # the step is exact for any dt: one 30 s step is the same process as 120 small ones
    x = wander_step(
        np.zeros(100_000),
        30.0,
        Wander(sigma, tau),
        np.random.default_rng(0).standard_normal(100_000),
    )
    assert x.std() == pytest.approx(sigma * math.sqrt(1 - math.exp(-2.0)), rel=0.02)
    # white noise adds its own variance, drawn afresh each time
    pe = PositionError(n, wander=Wander(sigma, tau, white_m=1.0), seed=2)
    a, b = pe.offset_enu(0.0).copy(), pe.offset_enu(0.01).copy()
    assert a[:, :2].std() == pytest.approx(math.hypot(sigma, 1.0), rel=0.03)
    assert (a - b)[:, :2].std() == pytest.approx(math.sqrt(2.0), rel=0.05)
    assert pe.offset_enu(0.01) is pe.offset_enu(0.01)  # one value per tick


def test_wander_on_the_wire_is_the_model_error():
    pe = PositionError(2, wander=Wander(5.0, 20.0), seed=3)
    f, link, srv = rig(2, pe)
    truth, err = {}, {}

    def keep(t):
        truth[round(t, 6)] = f.world.position_enu.copy()
        err[round(t, 6)] = pe.offset_enu(t).copy()

    srv.after_tick.append(keep)
    for _ in range(300):
        srv.tick()
    rows = reported_offsets(f, link, "GLOBAL_POSITION_INT", truth)
    assert len(rows) > 20
    for t, i, e, n, u in rows:
        assert (e, n) == pytest.approx(tuple(err[round(t, 6)][i, :2]), abs=0.02)
        assert u == pytest.approx(0.0, abs=0.002)
    assert max(math.hypot(e, n) for _t, _i, e, n, _u in rows) > 1.0


def test_glitch_spec():
    g = Glitch.parse("3:20:23:200,0,0")
    assert (g.vehicles, g.start_s, g.end_s, g.north_m, g.east_m, g.up_m) == (
        frozenset({3}),
        20.0,
        23.0,
        200.0,
        0.0,
        0.0,
    )
    assert g.on(20.0) and g.on(22.99) and not g.on(23.0) and not g.on(19.99)
    assert Glitch.parse("1-2,4:0:1:1,2,3").rows(4).tolist() == [0, 1, 3]
    for bad in (
        "3:20:23",
        "3:23:20:1,0,0",
        "3:a:23:1,0,0",
        "3:1:2:1,0",
        "x:1:2:1,0,0",
        "3:-1:2:1,0,0",
        "3:1:inf:1,0,0",
    ):
        with pytest.raises(ValueError):
            Glitch.parse(bad)


# ---- the truth log -------------------------------------------------------------------------------
def test_truth_log_rows_timing_and_values(tmp_path):
    f, _link, srv = rig(3)
    assert f.set_mode(2, Mode.GUIDED) and f.arm(2, force=True) == M.MAV_RESULT_ACCEPTED
    assert f.takeoff(2, 4.0) == M.MAV_RESULT_ACCEPTED
    wall = [0.0]

    def clock():
        wall[0] += 0.05  # 50 ms of wall time per call: a flush every 20 calls
        return wall[0]

    path = tmp_path / "truth.csv"
    log = TruthLog(path, f.world, f.ltp, f.sysids, clock=clock)
    srv.after_tick.append(log.tick)
    truth = {}
    srv.after_tick.append(lambda t: truth.__setitem__(round(t, 3), f.world.position_enu.copy()))
    truth[0.0] = f.world.position_enu.copy()
    for _ in range(150):
        srv.tick()
    on_disk = path.read_text().splitlines()  # flushed without being closed
    assert on_disk[0] == HEADER and len(on_disk) > 1 + 3 * 10
    for _ in range(55):
        srv.tick()  # to 2.05 s
    log.close()
    lines = path.read_text().splitlines()
    assert lines[0] == HEADER
    rows = [line.split(",") for line in lines[1:]]
    assert len(rows) == log.rows == 3 * 21  # t = 0.0, 0.1, ... 2.0
    times = sorted({float(r[0]) for r in rows})
    assert times == pytest.approx([k / 10 for k in range(21)], abs=1e-9)
    geod = Geod(ellps="WGS84")
    for r in rows:
        t, sysid = float(r[0]), int(r[1])
        lat, lon, alt, e, n, u = map(float, r[2:])
        want = truth[round(t, 3)][sysid - 1]
        assert (e, n, u) == pytest.approx(tuple(want), abs=1e-3)
        la, lo, al = f.ltp.enu_to_geodetic(want[None, :])
        assert (lat, lon) == pytest.approx((la[0], lo[0]), abs=1e-9)
        assert alt == pytest.approx(al[0], abs=1e-3)
        _, _, dist = geod.inv(HOME[1], HOME[0], lon, lat)
        assert dist == pytest.approx(math.hypot(e, n), abs=0.01)
    climbs = [float(r[7]) for r in rows if r[1] == "3"]
    assert climbs[-1] > 1.0 and climbs[0] == 0.0  # vehicle 3 took off


def test_truth_log_flushes_each_wall_second(tmp_path):
    f, _link, srv = rig(1)
    wall = [0.0]
    path = tmp_path / "t.csv"
    log = TruthLog(path, f.world, f.ltp, f.sysids, clock=lambda: wall[0])
    srv.after_tick.append(log.tick)
    written, on_disk = [], []
    for _ in range(300):  # 3 s simulated, each tick 0.0625 s of wall time (19 s)
        wall[0] += 0.0625
        srv.tick()
        written.append(log.rows)
        on_disk.append(len(path.read_text().splitlines()) - 1)
    # every row is on disk within a second of wall time (16 ticks) of being written
    for k in range(16, 300):
        assert on_disk[k] >= written[k - 16]
    assert on_disk[-1] < written[-1] or on_disk[-1] == written[-1]
    assert any(d < w for d, w in zip(on_disk, written, strict=True))  # buffered in between
    log.close()
    assert len(path.read_text().splitlines()) == 1 + 31
