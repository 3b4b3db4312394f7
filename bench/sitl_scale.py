"""Benchmark: how many MAVLink vehicles one SITL process serves in real time.

Run by hand (not part of the test suite):

    python3 bench/sitl_scale.py                       # N = 100, 500, 1000
    python3 bench/sitl_scale.py --counts 1000 1500 --duration 30
    python3 bench/sitl_scale.py --search 800 2000     # bisect the largest N that holds
    python3 bench/sitl_scale.py --counts 1000 --profile   # sampled profile of the SITL

For each N, ``python -m sitl --count N`` runs pinned to CPU 0 (one core) and this
process, pinned to CPU 1, is the load: one UDP socket per vehicle (pymavlink's
``udpout`` shape), HEARTBEAT at 1 Hz, GLOBAL_POSITION_INT asked at 10 Hz with
MAV_CMD_SET_MESSAGE_INTERVAL on top of the default streams, every vehicle taken
off to 5 m in GUIDED and then sent a SET_POSITION_TARGET_GLOBAL_INT (position +
velocity, a 2 m circle) at 10 Hz. Over the measurement window it counts, per
vehicle, the GLOBAL_POSITION_INT that arrive, and reads the simulated clock
from their time_boot_ms.

A run "holds" when simulated/wall time >= 0.99 and the GLOBAL_POSITION_INT rate
of 95 % of the vehicles, and their mean, are within 5 % of 10 Hz (wall clock).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import re
import select
import signal
import socket
import struct
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from swarmgcs.link.ports import free_udp_block

REPO = Path(__file__).resolve().parents[1]
ASKED_HZ = 10.0
LINE = re.compile(r"vehicle (\d+) sysid (\d+) udp \S+:(\d+) lat (\S+) lon (\S+) alt (\S+)")
GPI = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
ACK = mavlink.MAVLINK_MSG_ID_COMMAND_ACK



def free_base(count: int) -> int:
    return free_udp_block(count)


def pin(cpu: int) -> None:
    with contextlib.suppress(AttributeError, OSError):
        os.sched_setaffinity(0, {cpu})


def proc_cpu_s(pid: int) -> float:
    """utime + stime of a process, s."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@dataclass
class Result:
    n: int
    ratio: float
    rate_mean: float
    rate_p5: float
    rate_p95: float
    sim_rate_mean: float
    within: float
    sitl_cpu: float
    rx_datagrams_s: float
    tx_setpoints_s: float
    loadgen_cpu: float

    @property
    def holds(self) -> bool:
        return (
            self.ratio >= 0.99
            and abs(self.rate_mean - ASKED_HZ) <= 0.05 * ASKED_HZ
            and self.within >= 0.95
        )


class Load:
    """N ground-station sockets, one per vehicle."""

    def __init__(self, vehicles: list[dict]) -> None:
        self.v = vehicles
        self.n = len(vehicles)
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.socks = []
        self.ep = select.epoll()
        self.row_of_fd = {}
        for i, veh in enumerate(vehicles):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 18)
            s.bind(("127.0.0.1", 0))
            s.connect(("127.0.0.1", veh["port"]))
            s.setblocking(False)
            self.socks.append(s)
            self.row_of_fd[s.fileno()] = i
            self.ep.register(s.fileno(), select.EPOLLIN)
        self.gpi_count = np.zeros(self.n, dtype=np.int64)
        self.gpi_last_ms = np.zeros(self.n, dtype=np.int64)
        self.gpi_first_ms = np.full(self.n, -1, dtype=np.int64)
        self.acks = [set() for _ in range(self.n)]
        self.datagrams = 0
        self.max_ms = 0
        """The latest simulated time (ms) any vehicle has reported."""

    def send(self, i: int, msg) -> None:
        data = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        with contextlib.suppress(OSError):
            self.socks[i].send(data)

    def all(self, make) -> None:
        for i in range(self.n):
            self.send(i, make(i))

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while True:
            left = end - time.monotonic()
            if left <= 0:
                return
            for fd, _ in self.ep.poll(min(left, 0.01)):
                self._drain(self.row_of_fd[fd])

    def _drain(self, i: int) -> None:
        s = self.socks[i]
        for _ in range(64):
            try:
                data = s.recv(65535)
            except (BlockingIOError, ConnectionRefusedError):
                return
            self.datagrams += 1
            k = 0
            while k + 12 <= len(data) and data[k] == 0xFD:  # walk the MAVLink 2 frames
                plen = data[k + 1]
                msgid = data[k + 7] | (data[k + 8] << 8) | (data[k + 9] << 16)
                if msgid == GPI:
                    (t_ms,) = struct.unpack_from("<I", data + b"\0\0\0\0", k + 10)
                    self.max_ms = max(self.max_ms, t_ms)
                    self.gpi_count[i] += 1
                    self.gpi_last_ms[i] = t_ms
                    if self.gpi_first_ms[i] < 0:
                        self.gpi_first_ms[i] = t_ms
                elif msgid == ACK:
                    cmd = struct.unpack_from("<H", data + b"\0\0", k + 10)[0]
                    self.acks[i].add(cmd)
                k += 12 + plen + (13 if data[k + 2] & 1 else 0)

    def command_all(self, cmd: int, *p: float, tries: int = 5) -> int:
        """COMMAND_LONG to every vehicle until each has acked; returns how many did."""
        p = list(p) + [0.0] * (7 - len(p))
        for s in self.acks:
            s.discard(cmd)
        for _ in range(tries):
            missing = [i for i in range(self.n) if cmd not in self.acks[i]]
            if not missing:
                break
            for i in missing:
                self.send(i, self.mav.command_long_encode(self.v[i]["sysid"], 1, cmd, 0, *p))
            self.pump(0.5)
        return sum(cmd in a for a in self.acks)


def run(n: int, duration: float, warmup: float, profile: str | None) -> Result:
    base = free_base(n)
    cmd = [
        sys.executable,
        "-m",
        "sitl",
        "--count",
        str(n),
        "--base-port",
        str(base),
        "--min-separation",
        "3",
    ]
    if profile:
        cmd += ["--profile", profile]
    proc = subprocess.Popen(
        cmd,
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: pin(0),
    )
    try:
        vehicles = []
        for line in proc.stdout:
            m = LINE.match(line)
            if m:
                vehicles.append(
                    {
                        "sysid": int(m.group(2)),
                        "port": int(m.group(3)),
                        "lat": float(m.group(4)),
                        "lon": float(m.group(5)),
                    }
                )
            if "ready" in line:
                break
        if len(vehicles) != n:
            raise RuntimeError(f"sitl did not start: {proc.stderr.read()}")
        load = Load(vehicles)
        hb = lambda i: load.mav.heartbeat_encode(6, 8, 0, 0, 0)  # noqa: E731
        load.all(hb)
        load.pump(0.5)
        ok = load.command_all(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, GPI, 1e6 / ASKED_HZ)
        ok_mode = load.command_all(mavlink.MAV_CMD_DO_SET_MODE, 1, 4)
        ok_arm = load.command_all(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        ok_to = load.command_all(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5)
        print(
            f"  N={n}: interval {ok}, GUIDED {ok_mode}, armed {ok_arm}, took off {ok_to}",
            flush=True,
        )

        lat = np.array([v["lat"] for v in vehicles])
        lon = np.array([v["lon"] for v in vehicles])
        m_per_deg_lat = 111_132.0
        m_per_deg_lon = 111_320.0 * math.cos(math.radians(float(lat.mean())))
        phase = np.linspace(0, 2 * math.pi, n, endpoint=False)
        omega, radius = 0.5, 2.0
        period = 1.0 / ASKED_HZ

        def setpoints(t: float) -> None:
            a = omega * t + phase
            dn, de = radius * np.cos(a), radius * np.sin(a)
            vn, ve = -radius * omega * np.sin(a), radius * omega * np.cos(a)
            la = ((lat + dn / m_per_deg_lat) * 1e7).round().astype(np.int64).tolist()
            lo = ((lon + de / m_per_deg_lon) * 1e7).round().astype(np.int64).tolist()
            vn_l, ve_l = vn.tolist(), ve.tolist()
            for i in range(n):
                load.send(
                    i,
                    load.mav.set_position_target_global_int_encode(
                        0,
                        vehicles[i]["sysid"],
                        1,
                        mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                        0x0DC0,
                        la[i],
                        lo[i],
                        5.0,
                        vn_l[i],
                        ve_l[i],
                        0.0,
                        0,
                        0,
                        0,
                        0,
                        0,
                    ),
                )

        def drive(seconds: float) -> int:
            """Setpoints at 10 Hz on an absolute schedule, heartbeats at 1 Hz."""
            sent = 0
            t0 = time.monotonic()
            k = 0
            next_hb = t0
            while True:
                now = time.monotonic()
                if now - t0 >= seconds:
                    return sent
                if now >= next_hb:
                    load.all(hb)
                    next_hb += 1.0
                setpoints(now - t0)
                sent += n
                k += 1
                load.pump(max(0.0, t0 + k * period - time.monotonic()))

        drive(warmup)  # climb out and settle into the circles
        load.gpi_count[:] = 0
        load.gpi_first_ms[:] = -1
        d0, cpu0, lg0 = load.datagrams, proc_cpu_s(proc.pid), time.process_time()
        w0, ms0 = time.monotonic(), load.max_ms
        sent = drive(duration)
        wall = time.monotonic() - w0
        ratio = (load.max_ms - ms0) / 1000.0 / wall
        cpu = proc_cpu_s(proc.pid) - cpu0
        lg_cpu = time.process_time() - lg0
        got = load.gpi_count.copy()
        sim_span = (load.gpi_last_ms - load.gpi_first_ms) / 1000.0
        rate = got / wall
        sim_rate = np.where(sim_span > 0, (got - 1) / np.maximum(sim_span, 1e-9), 0.0)
        within = float(np.mean(np.abs(rate - ASKED_HZ) <= 0.05 * ASKED_HZ))
        return Result(
            n,
            ratio,
            float(rate.mean()),
            float(np.percentile(rate, 5)),
            float(np.percentile(rate, 95)),
            float(sim_rate.mean()),
            within,
            cpu / wall,
            (load.datagrams - d0) / wall,
            sent / wall,
            lg_cpu / wall,
        )
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            out, _ = proc.communicate(timeout=60)
            summary = [x for x in out.splitlines() if x.startswith("sitl: stopped")]
            if summary:
                print("  " + summary[-1], flush=True)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def report(r: Result) -> None:
    print(
        f"N={r.n:5d}  sim/wall {r.ratio:.3f}  GPI {r.rate_mean:.2f} Hz wall "
        f"(p5 {r.rate_p5:.2f}, p95 {r.rate_p95:.2f}; {100 * r.within:.0f}% within 5%), "
        f"{r.sim_rate_mean:.2f} Hz sim  |  SITL cpu {100 * r.sitl_cpu:.0f}%  "
        f"rx {r.rx_datagrams_s:.0f} dgram/s  tx {r.tx_setpoints_s:.0f} setpoints/s  "
        f"(load cpu {100 * r.loadgen_cpu:.0f}%)  -> {'holds' if r.holds else 'FAILS'}",
        flush=True,
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--counts", type=int, nargs="+", default=[100, 500, 1000])
    ap.add_argument(
        "--search",
        type=int,
        nargs=2,
        metavar=("LO", "HI"),
        default=None,
        help="bisect the largest N in [LO, HI] that holds (steps of 50)",
    )
    ap.add_argument("--duration", type=float, default=20.0, help="measurement window, s")
    ap.add_argument("--warmup", type=float, default=10.0, help="take-off and settle, s")
    ap.add_argument("--profile", action="store_true", help="sample the SITL's CPU, print the top")
    args = ap.parse_args()
    pin(1)
    print(
        f"sitl_scale: {os.cpu_count()} CPUs; SITL on CPU 0, load on CPU 1; "
        f"window {args.duration:g} s after {args.warmup:g} s",
        flush=True,
    )
    if args.search:
        lo, hi = args.search
        best = None
        while hi - lo > 50:
            mid = (lo + hi) // 2 // 50 * 50
            if mid <= lo:
                mid = lo + 50
            r = run(mid, args.duration, args.warmup, None)
            report(r)
            if r.holds:
                best, lo = mid, mid
            else:
                hi = mid
        print(f"largest N that holds: {best}")
        return 0
    for n in args.counts:
        prof = f"/tmp/sitl_scale_{n}.prof.txt" if args.profile else None
        report(run(n, args.duration, args.warmup, prof))
        if prof and os.path.exists(prof):
            print(f"  sampled CPU profile of the SITL at N={n} (whole run):")
            print("    " + Path(prof).read_text().replace("\n", "\n    "))
    return 0


if __name__ == "__main__":
    sys.exit(main())
