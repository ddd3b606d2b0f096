"""Wind acting on the simulated vehicle: mean wind, Dryden turbulence, discrete gusts.

Everything here is seeded (:class:`numpy.random.Generator`) and vectorised: a
turbulence realisation is generated once for the whole flight on a fixed time
grid (the plant step), so the simulator reads the wind by index.

Dryden turbulence follows the low-altitude model of MIL-F-8785C (identical in
spectrum to MIL-HDBK-1797):

* intensities: ``sigma_w = 0.1 W20`` and
  ``sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4`` with ``h`` the
  height above ground in feet and ``W20`` the wind speed at 20 ft; the named
  levels use ``W20`` = 15 / 30 / 45 knots (light / moderate / severe);
* scale lengths: ``L_w = h`` and ``L_u = L_v = h / (0.177 + 0.000823 h)^1.2``
  (feet; ``h`` clamped to the model's 10..1000 ft range);
* spectra (one-sided, spatial frequency ``Omega`` [rad/m])
  ``Phi_u = sigma_u^2 (2 L_u / pi) / (1 + (L_u Omega)^2)`` and
  ``Phi_v = sigma_v^2 (L_v / pi) (1 + 3 (L_v Omega)^2) / (1 + (L_v Omega)^2)^2``
  (``w`` like ``v``), turned into time with the frozen-field speed ``V``:
  ``Phi(omega) = Phi(Omega = omega / V) / V``.

The shaping filters ``1 / (1 + T s)`` and ``(1 + sqrt(3) T s) / (1 + T s)^2``
(``T = L / V``) are discretised exactly for white-noise input (the sampled
process has the continuous process's covariance at every sample) and started
in their stationary distribution, so a realisation is stationary from t = 0.
Axes: ``u`` along the horizontal mean-wind direction (east when there is no
mean wind), ``v`` horizontal to its left, ``w`` up.

A hovering multirotor has no airspeed of its own; the turbulence field is
taken to be carried past it by the mean wind, ``V = max(|mean wind|,
min_advection_mps)`` (configurable), and evaluated at one reference height
(the flight's height above terrain). Both are the usual simplifications of a
pre-generated Dryden field.

Gusts are the discrete "1 - cosine" shape: a gust of amplitude ``A`` and
duration ``d`` starting at ``t0`` adds ``A/2 (1 - cos(2 pi (t - t0) / d))`` along
its direction for ``t0 <= t <= t0 + d``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy import linalg, signal

from terrainflight.config import GustConfig, WindConfig

FT = 0.3048
"""One foot [m]."""
KNOT = 0.514444
"""One knot [m/s]."""

W20_BY_INTENSITY: dict[str, float] = {"light": 15 * KNOT, "moderate": 30 * KNOT, "severe": 45 * KNOT}
"""Wind speed at 20 ft [m/s] that defines each low-altitude turbulence level (MIL-F-8785C)."""


# --------------------------------------------------------------------------- #
# Dryden parameters and spectra
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class DrydenParams:
    """Intensities and scale lengths of the low-altitude Dryden model.

    Parameters
    ----------
    sigma : tuple of float
        Standard deviations ``(sigma_u, sigma_v, sigma_w)`` [m/s].
    length : tuple of float
        Scale lengths ``(L_u, L_v, L_w)`` [m].
    speed_mps : float
        Frozen-field advection speed ``V`` [m/s].
    """

    sigma: tuple[float, float, float]
    length: tuple[float, float, float]
    speed_mps: float

    @classmethod
    def low_altitude(cls, w20_mps: float, height_m: float, speed_mps: float) -> DrydenParams:
        """MIL-F-8785C low-altitude parameters.

        Parameters
        ----------
        w20_mps : float
            Wind speed at 20 ft [m/s] (sets the intensity).
        height_m : float
            Height above ground [m]; clamped to 10..1000 ft.
        speed_mps : float
            Frozen-field advection speed [m/s], > 0.
        """
        if speed_mps <= 0:
            raise ValueError(f"advection speed must be positive, got {speed_mps}")
        h_ft = min(max(height_m / FT, 10.0), 1000.0)
        den = 0.177 + 0.000823 * h_ft
        sigma_w = 0.1 * w20_mps
        sigma_uv = sigma_w / den**0.4
        l_w = h_ft * FT
        l_uv = h_ft / den**1.2 * FT
        return cls((sigma_uv, sigma_uv, sigma_w), (l_uv, l_uv, l_w), float(speed_mps))

    def psd(self, axis: int, freq_hz: np.ndarray) -> np.ndarray:
        """One-sided power spectral density of one component in time.

        Parameters
        ----------
        axis : int
            0 (u), 1 (v) or 2 (w).
        freq_hz : numpy.ndarray
            Frequencies [Hz].

        Returns
        -------
        numpy.ndarray
            PSD [(m/s)^2/Hz]; integrates over 0..inf Hz to ``sigma[axis]^2``.
        """
        sig, ell, V = self.sigma[axis], self.length[axis], self.speed_mps
        omega_s = 2 * np.pi * np.asarray(freq_hz, float) / V  # spatial frequency [rad/m]
        x2 = (ell * omega_s) ** 2
        if axis == 0:
            phi = sig**2 * (2 * ell / np.pi) / (1 + x2)
        else:
            phi = sig**2 * (ell / np.pi) * (1 + 3 * x2) / (1 + x2) ** 2
        # per spatial rad/m -> per temporal rad/s (divide by V) -> per Hz (times 2 pi)
        return phi / V * 2 * np.pi


def _expm(M: np.ndarray) -> np.ndarray:
    """Matrix exponential of a small matrix: scaling and squaring of a 16-term Taylor series."""
    norm = float(np.max(np.sum(np.abs(M), axis=1)))
    k = max(0, math.ceil(math.log2(norm))) + 1 if norm > 0 else 0
    A = M / 2.0**k
    E = np.eye(M.shape[0])
    term = np.eye(M.shape[0])
    for i in range(1, 17):
        term = term @ A / i
        E = E + term
    for _ in range(k):
        E = E @ E
    return E


def _shaping_filter(axis: int, T: float) -> tuple[np.ndarray, np.ndarray]:
    """Numerator, denominator (in s) of the Dryden shaping filter, unit DC gain."""
    if axis == 0:
        return np.array([1.0]), np.array([T, 1.0])
    return np.array([math.sqrt(3) * T, 1.0]), np.array([T * T, 2 * T, 1.0])


@dataclass(frozen=True)
class _DiscreteProcess:
    """Exact discretisation of a stationary Gauss-Markov process ``y = C x``."""

    Ad: np.ndarray
    L: np.ndarray  # Cholesky factor of the process-noise covariance
    C: np.ndarray
    P: np.ndarray  # stationary state covariance

    @classmethod
    def from_filter(cls, num: np.ndarray, den: np.ndarray, sigma: float, dt: float) -> _DiscreteProcess:
        A, B, C, _ = signal.tf2ss(num, den)
        P = linalg.solve_continuous_lyapunov(A, -B @ B.T)
        scale = sigma / math.sqrt(float((C @ P @ C.T)[0, 0]))
        P = P * scale**2
        Ad = _expm(A * dt)
        Q = P - Ad @ P @ Ad.T
        Q = 0.5 * (Q + Q.T)
        w, V = np.linalg.eigh(Q)
        L = V @ np.diag(np.sqrt(np.clip(w, 0.0, None)))
        return cls(Ad, L, C, P)

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` consecutive samples, started in the stationary distribution."""
        nx = self.Ad.shape[0]
        w, V = np.linalg.eigh(self.P)
        x0 = V @ (np.sqrt(np.clip(w, 0.0, None)) * rng.standard_normal(nx))
        e = rng.standard_normal((nx, n))
        y = np.zeros(n)
        # forced response from a zero state: one SISO filter per noise channel
        for j in range(nx):
            bz, az = signal.ss2tf(self.Ad, self.L[:, [j]], self.C, np.zeros((1, 1)))
            y += signal.lfilter(np.atleast_1d(bz.ravel()), az, e[j])
        # free response of the initial state: y_k = C Ad^k x0 obeys the characteristic recursion
        az = np.poly(self.Ad)
        first = []
        xk = x0.copy()
        for _ in range(min(nx, n)):
            first.append(float((self.C @ xk)[0]))
            xk = self.Ad @ xk
        free = np.zeros(n)
        free[: len(first)] = first
        if n > nx:
            zi = signal.lfiltic([1.0], az, first[::-1])
            free[nx:], _ = signal.lfilter([1.0], az, np.zeros(n - nx), zi=zi)
        return y + free


class DrydenTurbulence:
    """One seeded realisation of Dryden turbulence on a regular time grid.

    Parameters
    ----------
    params : DrydenParams
        Intensities, scale lengths, advection speed.
    dt_s : float
        Sample period [s] (use the plant step).
    duration_s : float
        Length of the realisation [s]; later times hold the last sample.
    rng : numpy.random.Generator
        Source of randomness.
    mean_direction : array-like, shape (3,)
        Mean wind vector (ENU) whose horizontal direction is the ``u`` axis;
        east when it has no horizontal part.
    """

    def __init__(
        self,
        params: DrydenParams,
        dt_s: float,
        duration_s: float,
        rng: np.random.Generator,
        mean_direction: Sequence[float] = (1.0, 0.0, 0.0),
    ) -> None:
        if dt_s <= 0 or duration_s <= 0:
            raise ValueError("dt_s and duration_s must be positive")
        self.params = params
        self.dt_s = float(dt_s)
        n = math.ceil(duration_s / dt_s) + 1
        uvw = np.empty((n, 3))
        for axis in range(3):
            T = params.length[axis] / params.speed_mps
            num, den = _shaping_filter(axis, T)
            proc = _DiscreteProcess.from_filter(num, den, params.sigma[axis], self.dt_s)
            uvw[:, axis] = proc.sample(n, rng)
        self.uvw = uvw
        """Samples in the wind axes ``(u, v, w)`` [m/s], shape (n, 3)."""
        d = np.asarray(mean_direction, float)
        heading = math.atan2(d[1], d[0]) if math.hypot(d[0], d[1]) > 1e-9 else 0.0
        c, s = math.cos(heading), math.sin(heading)
        self.axes = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        """Columns: the ``u``, ``v``, ``w`` directions in ENU."""
        self.samples = uvw @ self.axes.T
        """Samples in ENU [m/s], shape (n, 3); row k is time ``k dt_s``."""

    @property
    def times(self) -> np.ndarray:
        """Sample times [s], shape (n,)."""
        return np.arange(self.samples.shape[0]) * self.dt_s

    def velocity(self, t: np.ndarray | float) -> np.ndarray:
        """Turbulent velocity [m/s] at times ``t`` [s], linearly interpolated; shape ``(*t.shape, 3)``."""
        tt = np.asarray(t, float)
        k = np.clip(tt / self.dt_s, 0.0, self.samples.shape[0] - 1.0)
        k0 = np.minimum(np.floor(k).astype(int), self.samples.shape[0] - 2)
        a = (k - k0)[..., None]
        return (1 - a) * self.samples[k0] + a * self.samples[k0 + 1]


# --------------------------------------------------------------------------- #
# Gusts
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class Gust:
    """A discrete "1 - cosine" gust.

    Parameters
    ----------
    t_s : float
        Start time [s].
    duration_s : float
        Duration [s]; the peak is at ``t_s + duration_s / 2``.
    amplitude_mps : float
        Peak air speed added [m/s].
    direction : numpy.ndarray, shape (3,)
        Unit vector (ENU) the air moves toward.
    """

    t_s: float
    duration_s: float
    amplitude_mps: float
    direction: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))

    @classmethod
    def from_config(cls, cfg: GustConfig) -> Gust:
        """Gust of a mission-file entry (direction counter-clockwise from east, elevation up)."""
        az, el = math.radians(cfg.direction_deg), math.radians(cfg.elevation_deg)
        d = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        return cls(cfg.t_s, cfg.duration_s, cfg.amplitude_mps, d)

    def velocity(self, t: np.ndarray | float) -> np.ndarray:
        """Gust velocity [m/s] at times ``t`` [s]; shape ``(*t.shape, 3)``."""
        tt = np.asarray(t, float)
        phase = (tt - self.t_s) / self.duration_s
        inside = (phase >= 0) & (phase <= 1)
        mag = np.where(inside, 0.5 * self.amplitude_mps * (1 - np.cos(2 * np.pi * phase)), 0.0)
        return mag[..., None] * self.direction


# --------------------------------------------------------------------------- #
# Wind = mean + turbulence + gusts
# --------------------------------------------------------------------------- #
class Wind:
    """Air velocity over time: mean wind, optional Dryden turbulence, gusts.

    Parameters
    ----------
    mean_mps : array-like, shape (3,)
        Mean wind, ENU [m/s] (the velocity of the air, i.e. the direction it blows toward).
    turbulence : DrydenTurbulence or None
        A turbulence realisation, or None for none.
    gusts : sequence of Gust
        Discrete gusts.
    """

    def __init__(
        self,
        mean_mps: Sequence[float] = (0.0, 0.0, 0.0),
        turbulence: DrydenTurbulence | None = None,
        gusts: Sequence[Gust] = (),
    ) -> None:
        self.mean = np.asarray(mean_mps, float).reshape(3)
        self.turbulence = turbulence
        self.gusts = tuple(gusts)
        self.config: WindConfig | None = None
        """The mission-file section this wind was built from (set by :meth:`from_config`)."""

    @classmethod
    def calm(cls) -> Wind:
        """Still air."""
        return cls()

    @classmethod
    def from_config(cls, cfg: WindConfig, dt_s: float, duration_s: float, height_m: float = 3.0) -> Wind:
        """Build the wind of a mission file.

        Parameters
        ----------
        cfg : WindConfig
            The mission's ``wind`` section (seeded by ``cfg.seed``).
        dt_s : float
            Turbulence sample period [s] (the plant step).
        duration_s : float
            Longest simulated time [s].
        height_m : float
            Reference height above ground for the turbulence scales [m], unless
            ``cfg.reference_height_m`` is given.
        """
        mean = np.asarray(cfg.mean_mps, float)
        turb = None
        if cfg.turbulence != "none":
            w20 = cfg.w20_mps if cfg.w20_mps is not None else W20_BY_INTENSITY[cfg.turbulence]
            height = cfg.reference_height_m if cfg.reference_height_m is not None else height_m
            speed = max(float(np.linalg.norm(mean)), cfg.min_advection_mps)
            params = DrydenParams.low_altitude(w20, height, speed)
            turb = DrydenTurbulence(params, dt_s, duration_s, np.random.default_rng(cfg.seed), mean)
        wind = cls(mean, turb, [Gust.from_config(g) for g in cfg.gusts])
        wind.config = cfg
        return wind

    def velocity(self, t: np.ndarray | float) -> np.ndarray:
        """Air velocity, ENU [m/s], at times ``t`` [s]; shape ``(*t.shape, 3)``."""
        tt = np.asarray(t, float)
        out = np.broadcast_to(self.mean, (*tt.shape, 3)).copy()
        if self.turbulence is not None:
            out += self.turbulence.velocity(tt)
        for g in self.gusts:
            out += g.velocity(tt)
        return out

    def table(self, dt_s: float, n: int) -> np.ndarray:
        """Air velocity at ``k dt_s`` for ``k = 0..n-1``, shape (n, 3) [m/s].

        Exact turbulence samples when ``dt_s`` is the turbulence's own period.
        """
        t = np.arange(n) * dt_s
        if self.turbulence is not None and math.isclose(dt_s, self.turbulence.dt_s):
            m = min(n, self.turbulence.samples.shape[0])
            out = np.broadcast_to(self.mean, (n, 3)).copy()
            out[:m] += self.turbulence.samples[:m]
            out[m:] += self.turbulence.samples[-1]
            for g in self.gusts:
                out += g.velocity(t)
            return out
        return self.velocity(t)

    def describe(self) -> dict[str, object]:
        """JSON-ready summary (for ``flight.json``)."""
        out: dict[str, object] = {"mean_mps": self.mean.tolist(), "gusts": len(self.gusts)}
        if self.config is not None:
            out["config"] = self.config.model_dump(mode="json")
        if self.turbulence is not None:
            p = self.turbulence.params
            out["turbulence"] = {
                "model": "dryden-mil-f-8785c-low-altitude",
                "sigma_mps": list(p.sigma),
                "scale_length_m": list(p.length),
                "advection_speed_mps": p.speed_mps,
            }
        else:
            out["turbulence"] = None
        return out
