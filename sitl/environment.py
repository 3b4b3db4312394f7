"""What the world does to the vehicles and to their sensors: wind and GPS noise.

Both are optional and driven by an injected ``numpy.random.Generator``, so the
same seed gives the same flight bit for bit. Both are vectorised over N.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Wind:
    """A mean wind plus per-vehicle gusts (first-order Gauss-Markov), acting through drag."""

    mean_enu_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """m/s, ENU: the steady wind."""
    gust_sigma_m_s: float = 0.0
    """m/s: standard deviation of each gust component."""
    gust_time_constant_s: float = 2.0
    """s: correlation time of the gusts."""
    drag_n_per_m_s: float = 0.25
    """N/(m/s): linear drag, F = c (w - v), of the airframe in air."""


class WindField:
    """The gust state of N vehicles: advance with :meth:`force`, once per physics step."""

    def __init__(self, wind: Wind, n: int, rng: np.random.Generator) -> None:
        self.wind = wind
        self.rng = rng
        self.gust_enu_m_s = np.zeros((n, 3))
        """(N, 3) m/s, ENU: the current gust of each vehicle."""

    def force(self, velocity_enu: np.ndarray, dt: float) -> np.ndarray:
        """(N, 3) vehicle velocity (m/s, ENU) -> (N, 3) drag force (N, ENU); advances the gusts."""
        w = self.wind
        if w.gust_sigma_m_s > 0.0:
            a = np.exp(-dt / w.gust_time_constant_s)
            noise = self.rng.standard_normal(self.gust_enu_m_s.shape)
            kick = w.gust_sigma_m_s * np.sqrt(1 - a * a) * noise
            self.gust_enu_m_s = a * self.gust_enu_m_s + kick
        air = np.asarray(w.mean_enu_m_s) + self.gust_enu_m_s
        return w.drag_n_per_m_s * (air - velocity_enu)


@dataclass(frozen=True)
class GpsNoise:
    """GPS error: a slowly wandering bias (Gauss-Markov) plus white noise on each fix."""

    horizontal_sigma_m: float = 0.3
    """m: white noise per horizontal axis on each fix."""
    vertical_sigma_m: float = 0.5
    """m: white noise on altitude."""
    bias_sigma_m: float = 0.5
    """m: standard deviation of the wandering bias per axis (stationary)."""
    bias_time_constant_s: float = 60.0
    """s: correlation time of the bias."""
    velocity_sigma_m_s: float = 0.05
    """m/s: white noise per velocity axis."""


class GpsReceiver:
    """Noisy fixes for N vehicles; the bias state advances with the time between fixes."""

    def __init__(self, noise: GpsNoise, n: int, rng: np.random.Generator) -> None:
        self.noise = noise
        self.rng = rng
        self.bias_enu_m = noise.bias_sigma_m * rng.standard_normal((n, 3))
        """(N, 3) m, ENU: the current bias of each receiver."""

    def fix(
        self, position_enu: np.ndarray, velocity_enu: np.ndarray, dt: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """True (N, 3) position (m), velocity (m/s), ENU -> measured; dt: s since the last fix."""
        nz = self.noise
        a = np.exp(-max(dt, 0.0) / nz.bias_time_constant_s)
        shape = self.bias_enu_m.shape
        self.bias_enu_m = a * self.bias_enu_m + nz.bias_sigma_m * np.sqrt(
            1 - a * a
        ) * self.rng.standard_normal(shape)
        sigma = np.array([nz.horizontal_sigma_m, nz.horizontal_sigma_m, nz.vertical_sigma_m])
        pos = position_enu + self.bias_enu_m + sigma * self.rng.standard_normal(shape)
        vel = velocity_enu + nz.velocity_sigma_m_s * self.rng.standard_normal(shape)
        return pos, vel
