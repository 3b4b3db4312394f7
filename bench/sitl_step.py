"""Benchmark: the cost of one simulator step (World.step) at few and many vehicles.

Run by hand (not part of the test suite):

    python3 bench/sitl_step.py                          # N = 1 4 20 250 1000, this tree
    python3 bench/sitl_step.py --against HEAD~1         # A/B: beside sitl/ as of a git ref
    python3 bench/sitl_step.py --against HEAD~1 --check # ... and the same numbers, bit for bit
    python3 bench/sitl_step.py --n 1 20 --repeats 41 --clock wall

A "step" is one 10 ms server tick, World.step(4) at 400 Hz (the cost the in-process
tests and --speedup pay per tick); the figure per 2.5 ms physics step is a quarter of it.
Each figure is the median over --repeats samples of a block of steps, by default in
this thread's CPU time (time.thread_time: a shared machine's other load does not count;
--clock wall for time.perf_counter). Every vehicle flies (motors ACTIVE) at 20 m toward a
setpoint a few metres off.

--against REF loads the sitl/ package of the git ref REF (read with git show into a
temporary directory, under another package name; the working tree is not touched) and
times both in the same process, alternating which goes first, so the ratio is measured
under the same conditions. --check flies both through the same scenarios (mixed motor
states, ground contact, wind and GPS noise, per-vehicle cascade groups of several
vehicles) and reports whether every array is the same to the bit.
"""

from __future__ import annotations

import argparse
import importlib
import re
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from types import ModuleType

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

STEPS_PER_TICK = 4
"""World.step(4): one 10 ms server tick at 400 Hz."""


def load_sitl(ref: str | None) -> tuple[ModuleType, ModuleType, ModuleType]:
    """(world, params, environment) of this tree (ref None) or of git ref ``ref``."""
    if ref is None:
        names = ("sitl.world", "sitl.params", "sitl.environment")
        return tuple(importlib.import_module(m) for m in names)  # type: ignore[return-value]
    rev = subprocess.run(
        ["git", "-C", str(REPO), "rev-parse", "--short", ref],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    pkg = f"sitl_at_{rev}"
    root = Path(tempfile.mkdtemp(prefix="sitl_step_"))
    files = subprocess.run(
        ["git", "-C", str(REPO), "ls-tree", "-r", "--name-only", ref, "sitl"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    for name in files:
        data = subprocess.run(
            ["git", "-C", str(REPO), "show", f"{ref}:{name}"], capture_output=True, check=True
        ).stdout
        out = root / pkg / Path(name).relative_to("sitl")
        out.parent.mkdir(parents=True, exist_ok=True)
        if name.endswith(".py"):
            text = re.sub(r"(?m)^(\s*)(from|import) sitl(?=[.\s])", rf"\1\2 {pkg}", data.decode())
            out.write_text(text)
        else:
            out.write_bytes(data)
    sys.path.insert(0, str(root))
    names = (f"{pkg}.world", f"{pkg}.params", f"{pkg}.environment")
    return tuple(importlib.import_module(m) for m in names)  # type: ignore[return-value]


def make_world(sitl: tuple[ModuleType, ...], n: int):
    world, params, _ = sitl
    rng = np.random.default_rng(0)
    start = np.c_[rng.uniform(-500, 500, (n, 2)), np.full(n, 20.0)]
    w = world.World(params.load_airframe("f450"), start, rng=rng)
    w.motors[:] = world.Motors.ACTIVE
    w.setpoints.position_enu[:] = start + rng.uniform(-5, 5, (n, 3))
    w.step(2 * STEPS_PER_TICK)  # warm up (buffers, caches)
    return w


def time_block(w, block: int, clock) -> float:
    """s per World.step(4) over a block of ``block`` calls."""
    t0 = clock()
    for _ in range(block):
        w.step(STEPS_PER_TICK)
    return (clock() - t0) / block


def median_us(worlds: list, repeats: int, block: int, clock) -> list[float]:
    """Median µs per step of each world, the worlds timed in turn, their order alternating."""
    samples: list[list[float]] = [[] for _ in worlds]
    for r in range(repeats):
        order = range(len(worlds)) if r % 2 == 0 else reversed(range(len(worlds)))
        for k in order:
            samples[k].append(time_block(worlds[k], block, clock))
    return [statistics.median(s) * 1e6 for s in samples]


def scenario(sitl: tuple[ModuleType, ...], n: int, seed: int, kind: str) -> np.ndarray:
    """Every array the World keeps, after each of 300 steps of a scenario, in one vector."""
    world, params, env = sitl
    rng = np.random.default_rng(seed)
    pos = np.c_[rng.uniform(-50, 50, (n, 2)), rng.uniform(0.0, 15.0, n)]
    pos[::3, 2] = 0.0
    frame = params.load_airframe("f450-paper" if kind == "paper" else "f450")
    kw = {}
    if kind == "wind":
        kw = {"wind": env.Wind((2.0, -1.0, 0.0), 1.0), "gps": env.GpsNoise()}
    w = world.World(frame, pos, rng.uniform(-3, 3, n), rng=np.random.default_rng(seed), **kw)
    motors = rng.integers(0, 3, n)
    motors[: max(1, n // 2)] = int(world.Motors.ACTIVE)
    w.motors[:] = motors
    sp = w.setpoints
    sp.position_enu[:] = pos + rng.uniform(-30, 30, pos.shape)
    sp.position_enu[:, 2] = np.abs(sp.position_enu[:, 2])
    sp.velocity_enu[:] = rng.normal(0, 1, (n, 3))
    sp.yaw_rad[:] = rng.uniform(-3, 3, n)
    sp.position_valid[:] = rng.random((n, 3)) < 0.85
    if kind == "groups" and n >= 4:  # groups of two vehicles or more (see sitl.world)
        slow = replace(
            frame,
            cascade=replace(frame.cascade, position=params.Gains(1.5, 2.5), max_tilt_deg=20.0),
            limits=params.Limits(2.0, 1.0, 0.5),
        )
        w.set_cascade_frame(list(range(0, n, 2)), slow)
    out = []
    for k in range(75):
        if k == 40:
            w.motors[:] = int(world.Motors.ACTIVE)
            sp.position_enu[:, 2] = 0.0  # everyone down: contact, the land detector
        w.step(STEPS_PER_TICK)
        arrays = [w.state, w.rotor_speed, w.rotor_command, w.acceleration_enu]
        arrays += [w.landed_timer_s, w.on_ground, np.array([w.time_s])]
        if kind == "wind" and k % 10 == 0:
            arrays += list(w.gps_fix(0.1))
        out.append(np.concatenate([np.ravel(a).astype(float) for a in arrays]))
    return np.concatenate(out)


def check(a: tuple[ModuleType, ...], b: tuple[ModuleType, ...], counts: list[int]) -> bool:
    same = True
    for n in counts:
        for kind in ("f450", "paper", "wind", "groups"):
            x, y = scenario(a, n, n, kind), scenario(b, n, n, kind)
            if np.array_equal(x, y, equal_nan=True):
                continue
            same = False
            print(f"  N={n} {kind}: differ, max |a - b| = {np.nanmax(np.abs(x - y)):.3g}")
    return same


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, nargs="*", default=[1, 4, 20, 250, 1000])
    parser.add_argument("--repeats", type=int, default=21, help="samples per figure")
    parser.add_argument("--block", type=int, default=0, help="steps per sample (0: by N)")
    parser.add_argument("--clock", choices=("cpu", "wall"), default="cpu")
    parser.add_argument("--against", metavar="REF", help="git ref to compare with (A/B)")
    parser.add_argument("--check", action="store_true", help="with --against: same bits?")
    args = parser.parse_args()
    clock = time.thread_time if args.clock == "cpu" else time.perf_counter
    here = load_sitl(None)
    there = load_sitl(args.against) if args.against else None
    if args.check:
        if there is None:
            parser.error("--check needs --against")
        same = check(here, there, [1, 2, 6, 37, 250])
        print(f"--check: this tree and {args.against}: {'identical' if same else 'DIFFERENT'}")
    flags = f"--repeats {args.repeats} --clock {args.clock}"
    if args.block:
        flags += f" --block {args.block}"
    if args.against:
        flags += f" --against {shlex.quote(args.against)}"
    print(
        f"median µs per 10 ms step (World.step({STEPS_PER_TICK}), 400 Hz), "
        f"{args.clock} time, {args.repeats} samples"
    )
    if there is None:
        print(f"{'N':>6} {'µs/step':>10} {'µs/physics step':>16}  command")
    else:
        print(f"{'N':>6} {'this tree':>10} {args.against:>12} {'ratio':>7}  command")
    for n in args.n:
        block = args.block or max(2, min(50, 20000 // (n + 200)))
        worlds = [make_world(here, n)] + ([make_world(there, n)] if there else [])
        figures = median_us(worlds, args.repeats, block, clock)
        command = f"python3 bench/sitl_step.py --n {n} {flags}"
        if there is None:
            print(f"{n:>6} {figures[0]:>10.1f} {figures[0] / STEPS_PER_TICK:>16.1f}  {command}")
        else:
            ratio = figures[1] / figures[0]
            print(f"{n:>6} {figures[0]:>10.1f} {figures[1]:>12.1f} {ratio:>6.2f}x  {command}")
        sys.stdout.flush()


if __name__ == "__main__":
    main()
