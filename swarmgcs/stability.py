"""Will the formation law, sampled at T, settle? The sampled closed loop and its poles.

Model (``model = "pd"``, default): every vehicle is a point mass tracking through
the on-board position PD of the F450 cascade, per axis,

    a = kp (p_d - p) + kd (v_d - v),

with kp = 2 1/s^2, kd = 3 1/s horizontally (eqs. 39-40) and kp = 10, kd = 6
vertically (eq. 29); both loops are checked and the worst decides. The ground
station samples the law every T s and holds p_d = p + T u and v_d = u until the
next sample (zero-order hold, eq. 20 with the velocity
feed-forward). The inner attitude loop is taken as ideal. With repulsion off the
law is linear, u = -(k C + k_g I) e - k_vel C v, per axis, where C is the
consensus matrix (control.consensus_matrix); on the complete graph C has the
eigenvalue 0 (the centroid) and one more, mu = 1 (``normalised``) or N (``paper``).
In the eigenvectors of C each mode is a 2-state system (position, velocity):

    x_{k+1} = (Phi + Gamma K) x_k,   [Phi Gamma; 0 I] = expm([A B; 0 0] T),
    A = [[0, 1], [-kp, -kd]],  B = [[0, 0], [kp, kd]],  K = [[1 - T a, -T b], [-a, -b]],

with a = k mu + k_g, b = k_vel mu. The spectral radius over all modes decides:

``diverges``    radius >= 1;
``oscillates``  a pole of size >= 0.2 whose damping ratio (of s = ln z / T) is below
                0.4 (over 25 % overshoot): it rings, or alternates sign every sample
                (a negative real pole: the chatter of the raw law);
``ok``          otherwise.

When there is no anchor (k_g = 0) the centroid mode has the eigenvalue 1 (the
centroid is conserved, eq. 8): that neutral pole is reported, not counted.

``model = "ideal"`` is the paper's single integrator sampled at T:
p_{k+1} = p_k + T u_k, with the law reading the velocity flown in the last
period, v_k = u_{k-1}.

:func:`simulate_pd` runs the full (nonlinear: repulsion, common limit) law
through the same point-mass PD, exactly discretised, to check the verdicts.
"""

from __future__ import annotations

import functools
import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from swarmgcs import control
from swarmgcs.control import LawParams

POSITION_KP = 2.0
"""1/s^2: the on-board horizontal position loop's proportional gain (F450, eqs. 39-40)."""
POSITION_KD = 3.0
"""1/s: the on-board horizontal position loop's derivative gain."""
ALTITUDE_KP = 10.0
"""1/s^2: the on-board altitude loop's proportional gain (F450, eq. 29)."""
ALTITUDE_KD = 6.0
"""1/s: the on-board altitude loop's derivative gain."""
F450_PD = ((POSITION_KP, POSITION_KD), (ALTITUDE_KP, ALTITUDE_KD))
"""(kp, kd) of the F450 cascade's horizontal and vertical position loops."""


def pd_gains_from_response(wn: float, zeta: float) -> tuple[float, float]:
    """(kp 1/s^2, kd 1/s) of the position PD whose closed loop has natural frequency wn
    (1/s) and damping ratio zeta: kp = wn^2, kd = 2 zeta wn (what ``pd_gains`` takes, so
    an identified vehicle is checked as the F450's nominal loop is)."""
    return (wn * wn, 2.0 * zeta * wn)


MIN_DAMPING = 0.4
"""Damping ratio below which a significant pole counts as oscillating (a second-order
step response then overshoots by more than 25 %)."""
SIGNIFICANT_POLE = 0.2
"""Poles smaller than this decay within a few samples and are not judged for damping."""
MODELS = ("pd", "ideal")


class StabilityError(ValueError):
    """The law would diverge (or oscillate, when oscillation is refused) at these settings."""


class StabilityWarning(UserWarning):
    """The law would oscillate at these settings."""


@dataclass(frozen=True)
class StabilityResult:
    """The sampled closed loop's poles and what they mean."""

    verdict: str
    """``ok``, ``oscillates`` or ``diverges``."""
    radius: float
    """Spectral radius of the sampled closed loop (the neutral centroid pole excluded)."""
    damping: float
    """Smallest damping ratio among the significant poles (1 for real positive poles)."""
    message: str
    """One line for the operator: the verdict and, if not ok, which gain or T to change."""
    poles: np.ndarray
    """(2 * modes,) complex: every closed-loop pole, the neutral one included."""
    T: float
    """s: the sampling period checked."""
    n: int
    """Number of vehicles checked."""
    model: str
    """``pd`` (point mass through the position PD) or ``ideal`` (single integrator)."""
    max_T_s: float | None = None
    """s: the largest T up to the one checked at which the verdict is ok (None if ok)."""
    max_gain: float | None = None
    """The largest value of ``gain_name`` up to its current one that is ok at this T."""
    gain_name: str = ""
    """The gain the message says to change: k_f, k_p or k_g."""
    time_constant_s: float = math.inf
    """s: time constant of the slowest decaying mode, -T / ln(radius)."""

    @property
    def ok(self) -> bool:
        """True unless the law diverges: flying is allowed (``oscillates`` is a warning)."""
        return self.verdict != "diverges"

    @property
    def warning(self) -> bool:
        """True when the law converges but rings (``oscillates``): warn the operator."""
        return self.verdict == "oscillates"

    @property
    def overshoot_fraction(self) -> float:
        """Step overshoot of a second-order mode with ``damping``: exp(-pi z / sqrt(1 - z^2))."""
        z = self.damping
        if z >= 1.0:
            return 0.0
        if z <= 0.0:
            return 1.0
        return math.exp(-math.pi * z / math.sqrt(1.0 - z * z))


@functools.lru_cache(maxsize=1024)
def discretise_pd(kp: float, kd: float, T: float) -> tuple[np.ndarray, np.ndarray]:
    """(Phi (2, 2), Gamma (2, 2)): exact ZOH discretisation over T s of the position PD.

    State (p m, v m/s), held input (p_d m, v_d m/s): x_{k+1} = Phi x_k + Gamma w_k.
    Cached (read-only arrays): the searches for a stable gain keep T and the PD fixed and
    would otherwise repeat the same matrix exponential hundreds of times.
    """
    m = np.zeros((4, 4))
    m[0, 1] = 1.0
    m[1, :] = [-kp, -kd, kp, kd]
    e = expm(m * T)
    phi, gamma = e[:2, :2].copy(), e[:2, 2:].copy()
    phi.flags.writeable = False
    gamma.flags.writeable = False
    return phi, gamma


def mode_matrix(
    a: float, b: float, T: float, model: str = "pd", *, kp: float = POSITION_KP,
    kd: float = POSITION_KD, pd: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """(2, 2) sampled closed loop of one mode whose law is u = -a e - b v (a 1/s, b -)."""
    k = np.array([[1.0 - T * a, -T * b], [-a, -b]])
    if model == "ideal":
        # state (e_k, u_{k-1}): e_{k+1} = e_k + T u_k, u_k = -a e_k - b u_{k-1}
        return k
    phi, gamma = discretise_pd(kp, kd, T) if pd is None else pd
    return phi + gamma @ k


def graph_eigenvalues(n: int, params: LawParams, positions: np.ndarray | None = None):
    """Eigenvalues mu of the consensus matrix C (u_f = -k C e) for n vehicles.

    Complete graph: {0, 1} normalised, {0, N} paper (closed form). Other topologies
    need the (N, 3) m positions that define the graph; their eigenvalues are
    computed densely (and may be complex for the directed k-nearest graph).
    """
    if n < 1:
        raise StabilityError(f"need at least one vehicle, got N={n}")
    if params.topology == "complete":
        if n == 1:
            return np.array([0.0])
        return np.array([0.0, float(n) if params.law == "paper" else 1.0])
    if positions is None:
        raise StabilityError(
            f"topology {params.topology!r} needs the vehicles' positions to check stability"
        )
    graph = control.neighbour_graph(np.asarray(positions, dtype=float), params)
    return np.linalg.eigvals(control.consensus_matrix(graph, params))


def _poles(params: LawParams, mus: np.ndarray, T: float, model: str, pd_gains):
    """All poles (every mode, every PD loop), with a flag for the neutral centroid pole."""
    loops = [discretise_pd(kp, kd, T) for kp, kd in pd_gains] if model == "pd" else [None]
    poles, neutral = [], []
    for pd, mu in ((pd, mu) for pd in loops for mu in np.unique(np.round(mus, 12))):
        a = params.position_gain * mu + params.k_g
        b = params.velocity_gain * mu
        m = mode_matrix(complex(a) if np.iscomplex(a) else float(np.real(a)),
                        complex(b) if np.iscomplex(b) else float(np.real(b)), T, model,
                        pd=pd)
        z = np.linalg.eigvals(m)
        is_neutral = np.zeros(2, dtype=bool)
        if abs(a) == 0.0 and abs(b) == 0.0:
            # no anchor: the centroid mode holds still (eigenvalue 1), by design
            is_neutral[int(np.argmin(np.abs(z - 1.0)))] = True
        poles.extend(z)
        neutral.extend(is_neutral)
    return np.array(poles, dtype=complex), np.array(neutral, dtype=bool)


def _judge(poles: np.ndarray, neutral: np.ndarray, T: float) -> tuple[str, float, float]:
    live = poles[~neutral]
    if live.size == 0:
        return "ok", 0.0, 1.0
    radius = float(np.abs(live).max())
    big = live[np.abs(live) >= SIGNIFICANT_POLE]
    damping = 1.0
    if big.size:
        s = np.log(big) / T
        zeta = -s.real / np.abs(s)
        damping = float(zeta.min())
    if radius >= 1.0 - 1e-12:
        return "diverges", radius, damping
    if damping < MIN_DAMPING:
        return "oscillates", radius, damping
    return "ok", radius, damping


def _verdict(params, mus, T, model, pd_gains) -> str:
    return _judge(*_poles(params, mus, T, model, pd_gains), T)[0]


def _largest_ok(ok: Callable[[float], bool], x0: float) -> float | None:
    """The largest x in (0, x0] (scanned down geometrically, then bisected) with ok(x)."""
    hi, x = x0, x0
    for _ in range(80):
        x *= 0.8
        if ok(x):
            break
        hi = x
    else:
        return None
    lo = x
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if ok(mid):
            lo = mid
        else:
            hi = mid
    return lo


def check_stability(
    params: LawParams,
    n: int,
    *,
    T: float | None = None,
    pd_gains: tuple[tuple[float, float], ...] = F450_PD,
    model: str = "pd",
    positions: np.ndarray | None = None,
) -> StabilityResult:
    """The sampled closed loop of the law (repulsion off) for n vehicles at T (default params.T).

    pd_gains: (kp 1/s^2, kd 1/s) of each of the vehicles' position loops (default: the
    F450's horizontal 2/3 and vertical 10/6). ``positions`` ((N, 3) m ENU) is needed
    only for the ``knn`` and ``radius`` topologies.
    """
    if model not in MODELS:
        raise StabilityError(f"unknown model {model!r}; expected one of {MODELS}")
    T = params.T if T is None else float(T)
    if not T > 0.0:
        raise StabilityError(f"sampling period T must be > 0 s, got {T!r}")
    mus = graph_eigenvalues(n, params, positions)
    poles, neutral = _poles(params, mus, T, model, pd_gains)
    verdict, radius, damping = _judge(poles, neutral, T)
    tc = math.inf if radius <= 0.0 or radius >= 1.0 else -T / math.log(radius)
    where = f"at T = {T:g} s, N = {n} ({params.law} law, {model} model)"
    if verdict == "ok":
        neutral_note = "; centroid neutral (no anchor)" if neutral.any() else ""
        msg = (f"ok: spectral radius {radius:.3f} {where}, slowest time constant "
               f"{tc:.3g} s{neutral_note}")
        return StabilityResult(verdict, radius, damping, msg, poles, T, n, model,
                               time_constant_s=tc)

    # what would fix it: each gain alone, both consensus gains together, or T
    pos_name = "k_p" if params.law == "paper" else "k_f"
    vel_name = "k_d" if params.law == "paper" else "k_v"

    def ok_with(**changes: float) -> bool:
        return _verdict(params.with_(**changes), mus, T, model, pd_gains) == "ok"

    fixes, max_gain, gain_name = [], None, ""
    for name in (pos_name, vel_name, "k_g"):
        g0 = float(getattr(params, name))
        if g0 > 0.0:
            g = _largest_ok(lambda x, name=name: ok_with(**{name: x}), g0)
            if g is not None:
                fixes.append(f"lower {name} from {g0:g} to at most {g:.3g}")
                if max_gain is None:
                    max_gain, gain_name = g, name
    p0, v0 = params.position_gain, params.velocity_gain
    if not fixes and p0 > 0.0 and v0 > 0.0:
        c = _largest_ok(lambda x: ok_with(**{pos_name: p0 * x, vel_name: v0 * x}), 1.0)
        if c is not None:
            fixes.append(f"scale {pos_name} and {vel_name} together by at most {c:.3g} "
                         f"({pos_name} <= {p0 * c:.3g}, {vel_name} <= {v0 * c:.3g})")
            max_gain, gain_name = p0 * c, pos_name
    max_T = _largest_ok(lambda t: _verdict(params, mus, t, model, pd_gains) == "ok", T)
    if max_T is not None:
        fixes.append(f"lower T to at most {max_T:.3g} s")
    if params.law == "paper":
        fixes.append("use law = 'normalised'")
    mu_max = float(np.abs(mus).max())
    what = (f"diverges: spectral radius {radius:.4g} >= 1" if verdict == "diverges"
            else f"oscillates: damping ratio {damping:.2f} < {MIN_DAMPING}")
    fix = "; ".join(fixes) if fixes else "no smaller gain or T found that fixes it"
    msg = (f"{what} {where}, loop gains {pos_name}*mu = {params.position_gain * mu_max:.3g} 1/s, "
           f"{vel_name}*mu = {params.velocity_gain * mu_max:.3g}: {fix}")
    return StabilityResult(verdict, radius, damping, msg, poles, T, n, model, max_T_s=max_T,
                           max_gain=max_gain, gain_name=gain_name, time_constant_s=tc)


def check(params: LawParams, n: int, **kwargs: object) -> StabilityResult:
    """Shorthand for :func:`check_stability` (what the mission validator calls)."""
    return check_stability(params, n, **kwargs)  # type: ignore[arg-type]


def require_stable(
    params: LawParams, n: int, *, allow_oscillation: bool = False, **kwargs: object
) -> StabilityResult:
    """check_stability, then raise StabilityError if it diverges (or oscillates, unless
    allowed: then a StabilityWarning)."""
    res = check_stability(params, n, **kwargs)  # type: ignore[arg-type]
    if res.verdict == "diverges" or (res.verdict == "oscillates" and not allow_oscillation):
        raise StabilityError(f"formation law {res.message}")
    if res.verdict == "oscillates":
        warnings.warn(f"formation law {res.message}", StabilityWarning, stacklevel=2)
    return res


@dataclass(frozen=True)
class PdRun:
    """A run of the law through the point-mass position PD, sampled at T."""

    t: np.ndarray
    """(K + 1,) s: sample times."""
    p: np.ndarray
    """(K + 1, N, 3) m ENU: positions at the samples."""
    v: np.ndarray
    """(K + 1, N, 3) m/s ENU: velocities at the samples."""


def simulate_pd(
    p0: np.ndarray,
    goals: np.ndarray,
    params: LawParams,
    duration_s: float,
    *,
    pd_gains: tuple[tuple[float, float], ...] = (F450_PD[0], F450_PD[0], F450_PD[1]),
    members: np.ndarray | None = None,
    v0: np.ndarray | None = None,
    blowup_m: float = 1e6,
) -> PdRun:
    """Point masses tracking (p_d, v_d) = (p + T u, u) through the PD, held over each T.

    pd_gains: (kp 1/s^2, kd 1/s) for the x, y and z axes (default the F450's 2/3, 2/3,
    10/6). The full law (repulsion, common limit) is evaluated at every sample;
    between samples the PD is integrated exactly (:func:`discretise_pd`). Stops early
    once a position exceeds ``blowup_m`` (a diverging run). p0, goals: (N, 3) m ENU.
    """
    p = np.asarray(p0, dtype=float).copy()
    n = p.shape[0]
    v = np.zeros((n, 3)) if v0 is None else np.asarray(v0, dtype=float).copy()
    if len(pd_gains) != 3:
        raise StabilityError(f"pd_gains needs (kp, kd) for each of x, y, z, got {pd_gains!r}")
    mats = [discretise_pd(kp, kd, params.T) for kp, kd in pd_gains]
    phi = np.stack([m[0] for m in mats], axis=-1)  # (2, 2, 3): one matrix per axis
    gamma = np.stack([m[1] for m in mats], axis=-1)
    steps = round(duration_s / params.T)
    ps, vs = [p.copy()], [v.copy()]
    for _ in range(steps):
        u = control.formation_velocity(p, v, goals, params, members=members)
        p_d, v_d = control.setpoints(p, u, params.T)
        p, v = (phi[0, 0] * p + phi[0, 1] * v + gamma[0, 0] * p_d + gamma[0, 1] * v_d,
                phi[1, 0] * p + phi[1, 1] * v + gamma[1, 0] * p_d + gamma[1, 1] * v_d)
        ps.append(p.copy())
        vs.append(v.copy())
        if not np.isfinite(p).all() or np.abs(p).max() > blowup_m:
            break
    k = len(ps)
    return PdRun(t=params.T * np.arange(k), p=np.array(ps), v=np.array(vs))
