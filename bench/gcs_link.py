"""Benchmark: how many vehicles the ground-station link holds on one core.

N vehicles (one lightweight sender process) send HEARTBEAT at 1 Hz and GLOBAL_POSITION_INT
at 10 Hz; the ground station decodes everything into its state table and, every tick of
T = 0.1 s, reads all positions (ENU) and sends one SET_POSITION_TARGET_GLOBAL_INT per
vehicle. A tick's time is measured from its deadline to the end of its sends (lateness +
work). N "holds" when the 99th-percentile tick is under 50 ms and no telemetry frame went
missing (sequence gaps and sender/receiver counts agree).

The same measurement for pymavlink's mavutil ``recv_match`` loop is run beside it.

With ``--signing on`` the ground station gets a fresh 32-byte key (``signing_key=``): it signs
its setpoints and drops every frame not signed with it, and the sender signs its telemetry
with the same key (pymavlink, link id 0). ``--signing both`` runs each N unsigned then signed
and ends with a comparison: tick p50/p99, bytes per tick up (all the GCS sent in the
measured window: setpoints, and its 1 Hz heartbeats) and down (all the telemetry the
vehicles sent), the share of telemetry frames decoded, the frames the signing check dropped
(asserted 0 when signed), the CPU of the GCS, the sender's achieved GLOBAL_POSITION_INT rate
per vehicle (10 Hz asked) and its CPU, and signed/unsigned ratios.
mavutil runs unsigned only.

    python bench/gcs_link.py --n 100 500 1000 2000            # both, shared GCS port
    python bench/gcs_link.py --n 1000 --ports each --impl swarmgcs   # one port per vehicle
    python bench/gcs_link.py --n 1000 --signing both --impl swarmgcs  # cost of signing

Run by hand; not part of the test suite. Prints one table row per (N, implementation).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import resource
import selectors
import socket
import subprocess
import sys
import time
from dataclasses import dataclass

import numpy as np

T = 0.1
PER_NET = 250
"""Vehicles per network (MAVLink system ids 1-250)."""
HOME = (47.397742, 8.545594, 488.0)


# ============================================================== the sender process
def sender_main(args: argparse.Namespace) -> None:
    """N fake vehicles on one core: telemetry out, setpoints counted in."""
    from pymavlink.dialects.v20 import ardupilotmega as mav

    n = args.n[0]
    # vehicle i is system id i % 250 + 1 on network i // 250 (a system id has 8 bits)
    mavs = [mav.MAVLink(None, srcSystem=i % PER_NET + 1, srcComponent=1) for i in range(n)]
    if args.signed:  # the key comes on stdin
        from swarmgcs.link.signatures import timestamp_of

        key = bytes.fromhex(sys.stdin.readline())
        for m in mavs:
            m.signing.secret_key = key
            m.signing.link_id = 0
            m.signing.sign_outgoing = True
            m.signing.timestamp = timestamp_of(time.time())
    sel = selectors.DefaultSelector()
    socks: list[socket.socket] = []
    if args.gcs_ports:  # shared: each network's vehicles send to its GCS port from one socket
        gcs_ports = [int(p) for p in args.gcs_ports.split(",")]
        for _ in gcs_ports:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
            socks.append(s)
        dest: list = [("127.0.0.1", gcs_ports[i // PER_NET]) for i in range(n)]
        sock_of = [i // PER_NET for i in range(n)]
    else:  # each: vehicle i listens on base+i and answers whoever sent to it
        for i in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", args.base_port + i))
            s.setblocking(False)
            socks.append(s)
        dest = [None] * n
        sock_of = list(range(n))
    for k, s in enumerate(socks):
        sel.register(s, selectors.EVENT_READ, k)
    print(json.dumps({"ready": True}), flush=True)

    sent_gpi = 0
    sent_hb = 0
    setpoints = 0
    rx_bytes = 0
    tx_bytes = 0
    t0 = time.monotonic()
    cpu0 = time.process_time()
    end = t0 + args.duration
    phase = [(i / n) * T for i in range(n)]
    next_gpi = [t0 + p for p in phase]
    next_hb = [t0 + p for p in phase]  # heartbeat first, then telemetry
    hb = mav.MAVLink_heartbeat_message(2, 3, 0x81, 4, 4, 3)
    order = list(range(n))
    slice_s = 0.002
    while True:
        now = time.monotonic()
        if now >= end:
            break
        for i in order:
            d = dest[i]
            if d is None:
                continue
            m = mavs[i]
            if now >= next_hb[i]:
                buf = hb.pack(m)
                m.seq = (m.seq + 1) & 0xFF
                socks[sock_of[i]].sendto(buf, d)
                sent_hb += 1
                tx_bytes += len(buf)
                next_hb[i] += 1.0
            if now >= next_gpi[i]:
                k = sent_gpi
                msg = mav.MAVLink_global_position_int_message(
                    int((now - t0) * 1000), 473977420 + (i % 100) * 100,
                    85455940 + (i // 100) * 100, 498000, 10000, 10, 20, 0, 9000,
                )  # fmt: skip
                buf = msg.pack(m)
                m.seq = (m.seq + 1) & 0xFF
                # counted as sent even if the kernel refuses: it then shows as a gap
                with contextlib.suppress(BlockingIOError):
                    socks[sock_of[i]].sendto(buf, d)
                sent_gpi = k + 1
                tx_bytes += len(buf)
                next_gpi[i] += T
        # read setpoints (and, per-port, learn the GCS address) until the next slice
        for key, _ in sel.select(timeout=slice_s):
            s = key.fileobj
            while True:
                try:
                    data, addr = s.recvfrom(65535)
                except BlockingIOError:
                    break
                rx_bytes += len(data)
                if data[:1] == b"\xfd" and len(data) >= 10:
                    msgid = data[7] | (data[8] << 8) | (data[9] << 16)
                    if msgid == 86:
                        setpoints += 1
                if not args.gcs_ports and dest[key.data] is None:
                    dest[key.data] = addr
                    next_gpi[key.data] = max(next_gpi[key.data], time.monotonic())
                    next_hb[key.data] = time.monotonic()
    print(
        json.dumps(
            {
                "sent_gpi": sent_gpi,
                "sent_hb": sent_hb,
                "setpoints_received": setpoints,
                "rx_bytes": rx_bytes,
                "tx_bytes": tx_bytes,
                "seconds": time.monotonic() - t0,
                "cpu": time.process_time() - cpu0,
            }
        ),
        flush=True,
    )


# ============================================================== shared helpers
@dataclass
class Result:
    impl: str
    n: int
    ticks: list[float]
    work: list[float]
    sent: int
    received: int
    seq_lost: int
    setpoints_sent: int
    setpoints_received: int
    cpu: float
    found: int
    signed: bool = False
    up: float = np.nan
    """Bytes the GCS sent per tick in the measured window."""
    down: float = np.nan
    """Telemetry bytes the vehicles sent per T (the sender's whole run)."""
    rejected: int = 0
    """Frames the signing check dropped (link_stats()["signing_rejected"])."""
    sender_hz: float = np.nan
    """GLOBAL_POSITION_INT per vehicle per second the sender achieved (10 asked)."""
    sender_cpu: float = np.nan

    def row(self) -> str:
        tk = np.array(self.ticks) * 1e3 if self.ticks else np.array([np.nan])
        wk = np.array(self.work) * 1e3 if self.work else np.array([np.nan])
        dropped = self.sent - self.received
        holds = (
            self.found == self.n
            and np.percentile(tk, 99) < 50.0
            and dropped <= 0
            and self.seq_lost == 0
        )
        name = self.impl + ("+sign" if self.signed else "")
        return (
            f"{name:<13} {self.n:>5} {self.found:>5} {len(self.ticks):>5} "
            f"{np.median(tk):>8.2f} {np.percentile(tk, 99):>8.2f} {np.max(tk):>8.2f} "
            f"{np.median(wk):>8.2f} {self.sent:>8} {self.received:>8} {max(dropped, 0):>7} "
            f"{self.seq_lost:>6} {self.setpoints_received:>8}/{self.setpoints_sent:<8} "
            f"{100 * self.cpu:>5.0f}% {'yes' if holds else 'NO':>5}"
        )


HEADER = (
    f"{'impl':<13} {'N':>5} {'found':>5} {'ticks':>5} {'med ms':>8} {'p99 ms':>8} {'max ms':>8} "
    f"{'work ms':>8} {'tlm sent':>8} {'tlm rcvd':>8} {'dropped':>7} {'gaps':>6} "
    f"{'setpoints rcvd/sent':>17} {'cpu':>6} {'holds':>5}"
)


def start_sender(
    n: int,
    duration: float,
    gcs_ports: list[int] | None = None,
    base_port: int = 0,
    key: bytes | None = None,
):
    cmd = [sys.executable, __file__, "--sender", "--n", str(n), "--duration", str(duration)]
    cmd += ["--gcs-ports", ",".join(map(str, gcs_ports or [])), "--base-port", str(base_port)]
    cmd += ["--signed"] if key is not None else []
    stdin = subprocess.PIPE if key is not None else None
    proc = subprocess.Popen(cmd, stdin=stdin, stdout=subprocess.PIPE, text=True)
    if key is not None:  # the key on stdin, never on the command line
        proc.stdin.write(key.hex() + "\n")  # type: ignore[union-attr]
        proc.stdin.close()  # type: ignore[union-attr]
        proc.stdin = None  # communicate() would flush it
    line = proc.stdout.readline()  # type: ignore[union-attr]
    if not line or not json.loads(line).get("ready"):
        raise RuntimeError("sender did not start")
    return proc


def finish_sender(proc) -> dict:
    out, _ = proc.communicate(timeout=60)
    return json.loads(out.strip().splitlines()[-1])


def free_block(n: int) -> int:
    from swarmgcs.link.ports import free_udp_block

    # below the kernel's ephemeral range, so the GCS's own sockets cannot take them
    with open("/proc/sys/net/ipv4/ip_local_port_range") as f:
        low_eph = int(f.read().split()[0])
    return free_udp_block(n, low=10000, high=low_eph)


# ============================================================== swarmgcs
async def bench_swarmgcs(
    n: int, duration: float, ports: str, warmup: float, key: bytes | None = None
) -> Result:
    from swarmgcs.link import GroundStation

    nets = range(0, n, PER_NET)
    if ports == "shared":
        networks = ["udpin:127.0.0.1:0" for _ in nets]
    else:
        base = free_block(n)
        networks = [f"udpout:127.0.0.1:{base + k}-{base + min(n, k + PER_NET) - 1}" for k in nets]
    t_start = time.monotonic()
    if ports != "shared":  # the vehicles' ports are bound before the GCS opens its own
        proc = start_sender(n, warmup + duration, base_port=base, key=key)
    async with GroundStation(
        networks=networks, origin=HOME, request_streams=False, signing_key=key
    ) as gcs:
        if ports == "shared":
            gcs_ports = [a[1] for a in gcs.local_addresses()]
            t_start = time.monotonic()
            proc = start_sender(n, warmup + duration, gcs_ports=gcs_ports, key=key)
        loop = asyncio.get_running_loop()
        ok = await gcs.wait_until(
            lambda: len(gcs.table) >= n and not np.isnan(gcs.table.lat).any(), warmup
        )
        ids = np.asarray(gcs.sysids())
        rows = gcs.table.rows_of(ids)
        ticks: list[float] = []
        work: list[float] = []
        sp_sent = 0
        cpu0, wall0 = time.process_time(), time.monotonic()
        st0 = gcs.link_stats()
        deadline = loop.time()
        end = t_start + warmup + duration - 0.2
        offset = np.array([0.5, 0.0, 0.0])
        vel = np.tile([0.1, 0.0, 0.0], (len(ids), 1))
        while time.monotonic() < end and ok:
            now = loop.time()
            if now < deadline:
                await asyncio.sleep(deadline - now)
            w0 = loop.time()
            xyz = gcs.table.positions_enu()[rows]  # the law would read this
            sp_sent += gcs.send_setpoints_enu(ids, xyz + offset, vel)
            w1 = loop.time()
            ticks.append(w1 - deadline)
            work.append(w1 - w0)
            deadline += T
        cpu = (time.process_time() - cpu0) / max(1e-9, time.monotonic() - wall0)
        st1 = gcs.link_stats()  # the sender still runs: it stops 0.2 s after us
        info = await asyncio.to_thread(finish_sender, proc)
        await asyncio.sleep(0.3)
        gcs._refresh_rates(gcs.now())
        t = gcs.table
        sources = [st for c in gcs.codecs.values() for st in c.sources.values()]
        received = sum(st.received for st in sources)  # every frame decoded, all types
        seq_lost = sum(st.lost for st in sources)
        nt = max(1, len(ticks))
        return Result(
            "swarmgcs", n, ticks, work, info["sent_gpi"] + info["sent_hb"], received, seq_lost,
            sp_sent,
            info["setpoints_received"], cpu, len(t), key is not None,
            (st1["bytes_out"] - st0["bytes_out"]) / nt, info["tx_bytes"] * T / info["seconds"],
            gcs.link_stats()["signing_rejected"],
            info["sent_gpi"] / info["seconds"] / n, info["cpu"] / info["seconds"],
        )  # fmt: skip


# ============================================================== mavutil
def bench_mavutil(n: int, duration: float, warmup: float) -> Result:
    """The same loop written the usual mavutil way: one udpin connection per network,
    select() over them, recv_match() until each is empty, *_send() per vehicle per tick."""
    import select

    from pymavlink import mavutil

    conns = []
    for _ in range(0, n, PER_NET):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        s.close()
        c = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
        c.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        conns.append((c, port))
    proc = start_sender(n, warmup + duration, gcs_ports=[p for _, p in conns])
    fds = {c.fd: (k, c) for k, (c, _) in enumerate(conns)}
    t_start = time.monotonic()
    pos: dict[tuple[int, int], tuple[int, int, int]] = {}
    seq: dict[tuple[int, int], int] = {}
    lost = 0
    received = 0
    ticks: list[float] = []
    work: list[float] = []
    sp_sent = 0
    end = t_start + warmup + duration - 0.2
    measuring = False
    deadline = 0.0
    cpu0 = wall0 = 0.0
    types = ["GLOBAL_POSITION_INT", "HEARTBEAT"]
    while True:
        now = time.monotonic()
        if now >= end:
            break
        if not measuring and (len(pos) >= n or now - t_start > warmup):
            measuring = True
            deadline = now
            cpu0, wall0 = time.process_time(), now
        if measuring and now >= deadline:
            w0 = time.monotonic()
            for (k, sysid), (lat, lon, alt) in pos.items():
                conns[k][0].mav.set_position_target_global_int_send(
                    0, sysid, 1, 6, 0x0DC0, lat + 45, lon, alt / 1000.0, 0.1, 0.0, 0.0,
                    0, 0, 0, 0, 0,
                )  # fmt: skip
                sp_sent += 1
            w1 = time.monotonic()
            ticks.append(w1 - deadline)
            work.append(w1 - w0)
            deadline += T
            continue
        timeout = max(0.0, (deadline if measuring else now + 0.05) - time.monotonic())
        ready, _, _ = select.select(list(fds), [], [], timeout)
        for fd in ready:
            k, c = fds[fd]
            while (m := c.recv_match(type=types, blocking=False)) is not None:
                key = (k, m.get_srcSystem())
                sq = m.get_seq()
                last = seq.get(key)
                if last is not None:
                    lost += (sq - last - 1) & 0xFF
                seq[key] = sq
                received += 1
                if m.get_type() == "GLOBAL_POSITION_INT":
                    pos[key] = (m.lat, m.lon, m.relative_alt)
    cpu = (time.process_time() - cpu0) / max(1e-9, time.monotonic() - wall0) if measuring else 0
    info = finish_sender(proc)
    for c, _ in conns:  # drain what the sender sent while we were busy
        while c.recv_match(type=types, blocking=True, timeout=0.2) is not None:
            received += 1
        c.close()
    return Result(
        "mavutil", n, ticks, work, info["sent_gpi"] + info["sent_hb"], received, lost, sp_sent,
        info["setpoints_received"], cpu, len(pos),
    )  # fmt: skip


# ============================================================== signed against unsigned
def signing_table(pairs: list[tuple[Result, Result]]) -> str:
    """One block per N: the unsigned run, the signed run and signed/unsigned."""

    def cols(r: Result) -> list[float]:
        tk = np.array(r.ticks or [np.nan]) * 1e3
        rcvd = r.received / max(1, r.sent)
        return [np.median(tk), np.percentile(tk, 99), r.up, r.down, rcvd, r.cpu, r.sender_hz]

    lines = [
        "# signing: swarmgcs signed against unsigned (up: all the GCS sent, down: all the "
        "vehicles sent, per tick; rcvd: telemetry frames decoded / sent)",
        f"{'N':>5} {'run':<8} {'p50 ms':>8} {'p99 ms':>8} {'up B/tick':>10} "
        f"{'down B/tick':>11} {'rcvd':>7} {'rejected':>8} {'gcs cpu':>7} {'sender Hz':>9} "
        f"{'sender cpu':>10}",
    ]
    for u, g in pairs:
        for name, r in (("unsigned", u), ("signed", g)):
            c = cols(r)
            lines.append(
                f"{r.n:>5} {name:<8} {c[0]:>8.2f} {c[1]:>8.2f} {c[2]:>10.0f} {c[3]:>11.0f} "
                f"{100 * c[4]:>6.1f}% {r.rejected:>8} {100 * c[5]:>6.0f}% {c[6]:>9.2f} "
                f"{100 * r.sender_cpu:>9.0f}%"
            )
        q = [b / a for a, b in zip(cols(u), cols(g), strict=True)]
        lines.append(
            f"{u.n:>5} {'ratio':<8} {q[0]:>8.2f} {q[1]:>8.2f} {q[2]:>10.3f} {q[3]:>11.3f} "
            f"{q[4]:>7.3f} {'-':>8} {q[5]:>7.2f} {q[6]:>9.3f} {g.sender_cpu / u.sender_cpu:>10.2f}"
        )
    return "\n".join(lines)


# ============================================================== main
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[100, 500, 1000, 2000])
    ap.add_argument("--duration", type=float, default=10.0, help="measured seconds per run")
    ap.add_argument("--warmup", type=float, default=3.0)
    ap.add_argument("--impl", choices=["swarmgcs", "mavutil", "both"], default="both")
    ap.add_argument("--ports", choices=["shared", "each"], default="shared")
    ap.add_argument(
        "--signing",
        choices=["off", "on", "both"],
        default="off",
        help="MAVLink 2 signing (swarmgcs only); both: each N unsigned, then signed",
    )
    ap.add_argument("--sender", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--gcs-ports", default="", help=argparse.SUPPRESS)
    ap.add_argument("--base-port", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--signed", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.sender:
        sender_main(args)
        return
    _, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
    print(f"# T = {T} s, {args.duration:g} s measured per run, ports {args.ports}, "
          f"signing {args.signing}, {os.cpu_count()} cores, "
          f"python {sys.version.split()[0]}")  # fmt: skip
    print(HEADER, flush=True)
    from swarmgcs.link.signatures import new_key

    key = new_key()
    keys = {"off": [None], "on": [key], "both": [None, key]}[args.signing]
    runs: dict[tuple[int, bool], Result] = {}
    for n, k in ((n, k) for n in args.n for k in keys):
        if args.impl in ("swarmgcs", "both"):
            r = asyncio.run(bench_swarmgcs(n, args.duration, args.ports, args.warmup, k))
            print(r.row(), flush=True)
            assert k is None or r.rejected == 0, f"signed run: {r.rejected} frames rejected"
            runs[n, k is not None] = r
        if args.impl in ("mavutil", "both"):
            if k is not None:
                print(f"mavutil   {n:>5}  (signing: swarmgcs only)")
            elif args.ports != "shared":
                print(f"mavutil   {n:>5}  (mavutil's udpin answers only its last sender: "
                      "run it with --ports shared)")  # fmt: skip
            else:
                print(bench_mavutil(n, args.duration, args.warmup).row(), flush=True)
    if args.signing == "both" and runs:
        print(signing_table([(runs[n, False], runs[n, True]) for n in args.n]), flush=True)


if __name__ == "__main__":
    main()
