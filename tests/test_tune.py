"""`swarmgcs tune` (issue 16 item 5): identify each vehicle's closed-loop position response
from a flight log, then recommend law gains and T through the stability check."""

from __future__ import annotations

import contextlib
import io
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from swarmgcs import cli, stability, tune
from swarmgcs.control import LawParams
from swarmgcs.flightlog import FlightLog

ROOT = Path(__file__).resolve().parents[1]
MISSION = ROOT / "missions" / "square_triangle.toml"


def closed_loop_log(wn, zeta, tau=0.0, *, noise=0.005, seed=0, T=0.1, duration=20.0, goal=5.0):
    """One axis flown as the ground station flies it: every T the law u = -(p - goal)
    (capped at 2 m/s) from a noisy report, p_d = p + T u, v_d = u; the vehicle is the PD
    p'' = wn^2 (p_d - p) + 2 zeta wn (v_d - v) behind a delay tau, its position target
    moving at v_d between ticks; integrated at 1 ms. Returns (t, p, v, p_d, v_d) logged."""
    rng = np.random.default_rng(seed)
    kp, kd = wn * wn, 2.0 * zeta * wn
    h, every = 0.001, round(T / 0.001)
    p = v = 0.0
    target = (-1.0, 0.0, 0.0)  # (arrival s, p_d, v_d)
    pending, log = [], []
    for k in range(round(duration / h)):
        t = k * h
        if k % every == 0:
            pm, vm = p + rng.normal(0.0, noise), v + rng.normal(0.0, noise)
            u = float(np.clip(-(pm - goal), -2.0, 2.0))
            log.append((t, pm, vm, pm + T * u, u))
            pending.append((t + tau, pm + T * u, u))
        while pending and pending[0][0] <= t + 1e-12:
            target = pending.pop(0)
        p_target = target[1] + target[2] * max(0.0, t - target[0])
        a = kp * (p_target - p) + kd * (target[2] - v)
        v += a * h
        p += v * h
    return tuple(np.array(c) for c in zip(*log, strict=True))


@pytest.mark.parametrize(
    ("wn", "zeta", "tau"),
    [(1.414, 1.06, 0.0), (0.8, 0.5, 0.0), (3.16, 0.95, 0.05)],
    ids=["f450-horizontal", "slow", "f450-vertical-delayed"],
)
def test_the_fit_recovers_a_second_order_response_with_noise(wn, zeta, tau):
    t, p, v, p_d, v_d = closed_loop_log(wn, zeta, tau, seed=int(wn * 10))
    seg = tune.Segment(
        0,
        "step",
        t,
        *(np.column_stack([c] * 3) for c in (p, v, p_d, v_d)),
        moved=(True, False, False),
    )
    fit = tune.fit_vehicle_axis([seg], 0)
    assert fit is not None
    assert fit.wn == pytest.approx(wn, rel=0.10)
    assert fit.zeta == pytest.approx(zeta, rel=0.10)
    assert fit.residual_m < 0.02  # of the order of the 5 mm noise
    if tau == 0.0:
        assert fit.tau == 0.0  # a delay that does not help is not kept
    else:
        assert fit.tau == pytest.approx(tau, abs=0.02)
    assert tune.fit_vehicle_axis([seg], 1) is None  # an axis never excited is not fitted


def _change(n=20):
    xs, ys = np.meshgrid(np.arange(5) * 5.0, np.arange(4) * 5.0)
    p0 = np.column_stack([xs.ravel(), ys.ravel(), np.full(n, 30.0)])
    goals = p0 + [4.0, 3.0, 0.0]
    return tune.StageChange("triangle", 0.5, p0, np.zeros((n, 3)), goals, np.ones(n, bool), 25.0)


PAPER_LAW = LawParams(k_f=0.6, k_g=0.4, k_v=0.3, T=0.1)


def _recommend(wn, zeta):
    h = stability.pd_gains_from_response(wn, zeta)
    return tune.recommend(
        PAPER_LAW, 20, (h, stability.F450_PD[1]), (h, h, stability.F450_PD[1]), [_change()]
    )


def test_the_nominal_vehicle_keeps_the_missions_gains():
    mission, recommended, _ = _recommend(1.414, 1.06)
    assert recommended is mission and mission.passes
    assert (mission.k_f, mission.k_g, mission.k_v, mission.T) == (0.6, 0.4, 0.3, 0.1)
    assert mission.overshoot_m["triangle"] < 0.05


def test_a_slower_vehicle_gets_gains_that_keep_overshoot_under_tolerance():
    mission, rec, _tried = _recommend(0.7, 0.4)
    assert not mission.passes and mission.overshoot_m["triangle"] > 0.5  # over the tolerance
    assert rec.passes and rec.verdict == "ok"
    assert rec.overshoot_m["triangle"] <= tune.MARGIN * 0.5
    assert rec.k_f < 0.6 and rec.k_g < 0.4 and rec.k_f / rec.k_g == pytest.approx(1.5)
    # the stability check itself, on the identified loop, at the recommended setting
    h = stability.pd_gains_from_response(0.7, 0.4)
    res = stability.check_stability(
        PAPER_LAW.with_(k_f=rec.k_f, k_g=rec.k_g, T=rec.T), 20, pd_gains=(h,)
    )
    assert res.verdict == "ok"
    # monotone: a slower vehicle never gets larger gains
    _, slower, _ = _recommend(0.5, 0.4)
    assert slower.k_f <= rec.k_f


def test_pd_gains_from_response_keeps_the_nominal_check():
    wn, zeta = 2.0**0.5, 3.0 / (2.0 * 2.0**0.5)
    assert stability.pd_gains_from_response(wn, zeta) == pytest.approx(stability.F450_PD[0])
    nominal = stability.check_stability(PAPER_LAW, 20)
    same = stability.check_stability(
        PAPER_LAW,
        20,
        pd_gains=(
            stability.pd_gains_from_response(wn, zeta),
            stability.pd_gains_from_response(10.0**0.5, 6.0 / (2.0 * 10.0**0.5)),
        ),
    )
    assert same.radius == pytest.approx(nominal.radius) and same.verdict == nominal.verdict


# ---- bad input: one line naming the file, exit 2 ------------------------------------------
def _tune(capsys, *argv):
    code = cli.main(["tune", *map(str, argv)])
    out = capsys.readouterr()
    return code, out.out, out.err


def _log(directory: Path, kinds: list[str], rows: int) -> Path:
    log = FlightLog(
        directory,
        [1, 2],
        origin=(0.0, 0.0, 0.0),
        mission_name="square-triangle",
        stage_names=[f"s{i}" for i in range(len(kinds))],
        stage_kinds=kinds,
    )
    for k in range(rows):
        z = np.zeros((2, 3))
        log.tick(
            0.1 * k,
            0,
            0.0,
            0.0,
            5.0,
            position=z,
            velocity=z,
            setpoint_position=z,
            setpoint_velocity=z,
            goal=z,
        )
    log.close({"result": "ok"})
    return directory


def test_no_such_directory(tmp_path, capsys):
    code, out, err = _tune(capsys, tmp_path / "nope", "--mission", MISSION)
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and str(tmp_path / "nope") in err and "Traceback" not in err


def test_not_a_flight_log(tmp_path, capsys):
    code, _, err = _tune(capsys, tmp_path, "--mission", MISSION)
    assert code == 2 and err.count("\n") == 1 and "record.json" in err


def test_a_log_with_no_formation_stage(tmp_path, capsys):
    _log(tmp_path, ["takeoff", "land"], 50)
    code, _, err = _tune(capsys, tmp_path, "--mission", MISSION)
    assert code == 2 and err.count("\n") == 1
    assert "record.i32.gz" in err and "no formation stage" in err


def test_a_log_too_short(tmp_path, capsys):
    _log(tmp_path, ["formation"], 5)
    code, _, err = _tune(capsys, tmp_path, "--mission", MISSION)
    assert code == 2 and err.count("\n") == 1 and "too short" in err


def test_a_formation_where_nothing_moved(tmp_path, capsys):
    _log(tmp_path, ["formation"], 50)
    code, _, err = _tune(capsys, tmp_path, "--mission", MISSION)
    assert code == 2 and err.count("\n") == 1 and "moved" in err


def test_a_bad_mission_file(tmp_path, capsys):
    _log(tmp_path, ["formation"], 50)
    code, _, err = _tune(capsys, tmp_path, "--mission", tmp_path / "none.toml")
    assert code == 2 and err.count("\n") == 1 and "none.toml" in err


# ---- a flight of the bundled SITL -----------------------------------------------------
def _fly(mission_path: Path, log_dir: Path) -> dict:
    """Fly a mission on the bundled SITL in this process, in virtual time, with a flight log
    (tests/test_fast_mission.py's fly_in_memory); returns the summary."""
    sys.path.insert(0, str(Path(__file__).parent))
    from test_fast_mission import fly_in_memory
    from virtualtime import run_virtual

    from swarmgcs import mission as mission_mod

    m = mission_mod.load(mission_path)
    return run_virtual(fly_in_memory(m, log_dir), timeout=900.0)[0]


def tune_quietly(log_dir: Path, mission_path: Path):
    """`swarmgcs tune` once: (exit code, stdout, stderr, tune.json or None)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(["tune", str(log_dir), "--mission", str(mission_path)])
    result = json.loads((log_dir / "tune.json").read_text()) if code == 0 else None
    return code, out.getvalue(), err.getvalue(), result


def _triangle(summary: dict) -> dict:
    return next(s for s in summary["stages"] if s["name"] == "triangle")


CASCADE = {  # the airframe's position loops as a PD: wn = sqrt(kp), zeta = kd / (2 sqrt(kp))
    "h": (2.0**0.5, 3.0 / (2.0 * 2.0**0.5)),
    "z": (10.0**0.5, 6.0 / (2.0 * 10.0**0.5)),
}


def _cascade_step(axis: int, step_m: float = 1.0, duration_s: float = 8.0) -> tune.Segment:
    """The bundled SITL's physics and cascade alone (sitl.world, no link): a position step
    of ``step_m`` on ``axis`` with no velocity feed-forward, sampled at 10 Hz."""
    from sitl.params import load_airframe
    from sitl.world import World

    w = World(load_airframe("f450"), np.array([[0.0, 0.0, 30.0]]), np.array([np.pi / 2]))
    rows = []
    for k in range(round(duration_s / 0.01)):
        if k % 10 == 0:
            p_d = np.array([0.0, 0.0, 30.0])
            p_d[axis] += step_m if k >= 100 else 0.0
            w.setpoints.position_enu[0] = p_d
            w.setpoints.velocity_enu[0] = 0.0
            rows.append((k * 0.01, w.position_enu[0].copy(), w.velocity_enu[0].copy(), p_d))
        w.step(round(0.01 / w.dt))
    t = np.array([r[0] for r in rows])
    p, v, p_d = (np.array([r[i] for r in rows]) for i in (1, 2, 3))
    moved = tuple(bool(m) for m in np.abs(p_d - p_d[0]).max(axis=0) >= 0.5)
    return tune.Segment(0, "step", t, p, v, p_d, np.zeros_like(p_d), moved=moved)


@pytest.mark.parametrize(("axis", "loop"), [(0, "h"), (2, "z")])
def test_a_clean_step_on_the_sitl_cascade(axis, loop):
    """What the cascade's closed loop is, measured: its damping is the position PD's
    (within 10 %), its natural frequency is not (the inner loops: horizontal wn 1.14 1/s
    behind a 0.31 s delay against sqrt(2) = 1.41, vertical 3.6 against sqrt(10) = 3.16)."""
    fit = tune.fit_vehicle_axis([_cascade_step(axis)], axis)
    wn, zeta = CASCADE[loop]
    assert fit.zeta == pytest.approx(zeta, rel=0.10)
    assert fit.wn == pytest.approx(wn, rel=0.25)
    assert fit.residual_m < 0.005


def _with(text: str, **keys: object) -> str:
    """The mission text with [control] keys replaced and [sitl] keys added."""
    import re

    for key, value in keys.items():
        if key == "airframe":
            text = text.replace("[sitl]\n", f'[sitl]\nairframe = "{value}"\n', 1)
        else:
            text, n = re.subn(rf"(?m)^{key} = [^#\n]*", f"{key} = {value!r} ", text, count=1)
            assert n == 1, key
    return text


@pytest.mark.slow
def test_a_slower_airframe_is_tuned_and_flies_under_tolerance(tmp_path):
    """sitl/airframes/f450-soft.toml (soft, underdamped position gains) flown with the
    paper's gains overshoots the triangle past its tolerance; `tune` on that flight
    recommends smaller gains; flown with them the overshoot is under the tolerance."""
    soft = tmp_path / "soft.toml"
    # ten vehicles, not the paper's twenty: the same airframe and law, half the flying and
    # fitting (the paper's twenty are tuned in tests/test_fast_mission.py)
    text = MISSION.read_text().replace("count = 20 ", "count = 10 ", 1)
    assert "count = 10 " in text
    # landing at 1.5 m/s (default 0.5): 13 s less to simulate per flight, and the triangle
    # is what is tuned
    text = text.replace("[sitl]\n", "[sitl]\nparams = { LAND_SPEED = 150 }\n", 1)
    soft.write_text(_with(text, airframe="f450-soft"))
    first = _fly(soft, tmp_path / "first")
    tolerance = 0.5
    assert _triangle(first)["max_overshoot_m"] > tolerance
    code, out, err, result = tune_quietly(tmp_path / "first", soft)
    assert code == 0, err
    assert result["found"] and not result["keep_mission_gains"], out
    rec = result["recommended"]
    assert rec["k_f"] < 0.6 and rec["k_g"] < 0.4
    tuned_mission = tmp_path / "tuned.toml"
    tuned_mission.write_text(
        _with(soft.read_text(), k_f=round(rec["k_f"], 4), k_g=round(rec["k_g"], 4), T=rec["T"])
    )
    second = _fly(tuned_mission, tmp_path / "second")
    assert second["result"] == "ok"
    assert _triangle(second)["max_overshoot_m"] < tolerance
