"""Output-error least-squares fits of the inner-loop models, per axis and for a whole log.

The model is simulated with the logged attitude setpoints, and the parameters
(optionally with a pure input delay) minimize the difference between simulated and
logged attitude. :func:`identify` fits each axis (:func:`fit_axis`), computes VAF and
NRMSE, parameter standard deviations from the Jacobian at the optimum, and a
cross-validation (refit on the first part of the window, evaluate on the held-back
rest), and gates each model on its quality before its parameters are used.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import scipy.optimize

from terrainflight.errors import InputError, MethodFailure
from terrainflight.vehicles.params import PRESETS, VehicleParams, load_vehicle_file
from terrainflight.vehicles.sysid.drag import DragData, DragOptions, fit_drag
from terrainflight.vehicles.sysid.logs import AXES, AttitudeLog
from terrainflight.vehicles.sysid.models import (
    FIRST_ORDER_PARAMS,
    SECOND_ORDER_PARAMS,
    _first_order_parts,
    _second_order_parts,
    delayed,
)
from terrainflight.vehicles.sysid.results import AxisFit, Identification, IdentifyOptions, ModelFit
from terrainflight.vehicles.sysid.window import select_window

# Bounds of the least-squares search: wide enough for any multirotor inner loop,
# tight enough to keep the search away from degenerate models.
_BOUNDS: dict[str, tuple[float, float]] = {
    "K": (0.05, 20.0),  # [-]
    "tau": (0.005, 10.0),  # [s]
    "omega": (0.2, 200.0),  # [rad/s]
    "xi": (0.05, 10.0),  # [-]
    "delay": (0.0, 1.0),  # [s]; the upper bound is replaced by options.max_delay_s
}


def vaf(measured: np.ndarray, simulated: np.ndarray) -> float:
    """Variance accounted for, ``1 - var(y - y_sim) / var(y)`` [-] (1 is perfect)."""
    v = float(np.var(measured))
    return float("nan") if v <= 0 else 1.0 - float(np.var(measured - simulated)) / v


def nrmse(measured: np.ndarray, simulated: np.ndarray) -> float:
    """``rms(y - y_sim) / std(y)`` [-] (0 is perfect)."""
    s = float(np.std(measured))
    return float("nan") if s <= 0 else float(np.sqrt(np.mean((measured - simulated) ** 2))) / s


def _explained(measured: np.ndarray, cmd: np.ndarray, simulated: np.ndarray) -> float:
    """``1 - SSE(model) / SSE(attitude = command)`` [-]."""
    sse0 = float(np.sum((measured - cmd) ** 2))
    return float("nan") if sse0 <= 0 else 1.0 - float(np.sum((measured - simulated) ** 2)) / sse0


def _initial_rate(y: np.ndarray, dt: float) -> float:
    """Rate at the first sample from a least-squares line through the first 5 samples [rad/s]."""
    m = min(5, len(y))
    return float(np.polyfit(np.arange(m) * dt, y[:m], 1)[0])


class _AxisProblem:
    """Output-error residuals of one model on one axis; parameters in the order of ``names``."""

    def __init__(self, order: int, cmd: np.ndarray, y: np.ndarray, dt: float, fit_delay: bool) -> None:
        self.order, self.cmd, self.y, self.dt, self.fit_delay = order, cmd, y, dt, fit_delay
        self.y0 = float(y[0])
        self.rate0 = _initial_rate(y, dt)
        self.names: tuple[str, ...] = (FIRST_ORDER_PARAMS if order == 1 else SECOND_ORDER_PARAMS) + (
            ("delay",) if fit_delay else ()
        )

    def parts(self, shape: Sequence[float], delay: float) -> tuple[np.ndarray, np.ndarray]:
        u = delayed(self.cmd, self.dt, delay)
        if self.order == 1:
            return _first_order_parts(u, self.y0, self.dt, shape[0])
        return _second_order_parts(u, self.y0, self.rate0, self.dt, shape[0], shape[1])

    def simulate(self, p: np.ndarray) -> np.ndarray:
        delay = float(p[-1]) if self.fit_delay else 0.0
        forced, free = self.parts(p[1 : 1 + self.order], delay)
        return p[0] * forced + free

    def residual(self, p: np.ndarray) -> np.ndarray:
        return self.simulate(p) - self.y

    def best_gain(self, shape: Sequence[float], delay: float) -> tuple[float, float]:
        """Least-squares K for fixed shape parameters (the response is linear in K); and its SSE."""
        forced, free = self.parts(shape, delay)
        target = self.y - free
        den = float(forced @ forced)
        K = float(forced @ target) / den if den > 0 else 1.0
        K = min(max(K, _BOUNDS["K"][0]), _BOUNDS["K"][1])
        e = K * forced - target
        return K, float(e @ e)


def _start_points(problem: _AxisProblem, max_delay: float, tau_hint: float | None) -> np.ndarray:
    """Best point of a coarse grid over the shape parameters (and delay), K solved linearly."""
    delays = np.linspace(0.0, max_delay, 4) if problem.fit_delay else np.array([0.0])
    if problem.order == 1:
        shapes = [(tau,) for tau in np.geomspace(0.02, 2.0, 24)]
    else:
        base = 1.0 / tau_hint if tau_hint else 5.0
        shapes = [
            (om, xi) for om in base * np.geomspace(0.5, 6.0, 10) for xi in (0.3, 0.5, 0.7, 0.9, 1.2, 1.8)
        ]
    best: tuple[float, np.ndarray] | None = None
    for d in delays:
        for shape in shapes:
            K, sse = problem.best_gain(shape, float(d))
            if best is None or sse < best[0]:
                best = (sse, np.array([K, *shape] + ([float(d)] if problem.fit_delay else [])))
    assert best is not None
    return best[1]


def _bounds(names: Sequence[str], max_delay: float) -> tuple[np.ndarray, np.ndarray]:
    lo = np.array([_BOUNDS[n][0] for n in names])
    hi = np.array([max_delay if n == "delay" else _BOUNDS[n][1] for n in names])
    return lo, hi


def _solve(problem: _AxisProblem, max_delay: float, tau_hint: float | None) -> scipy.optimize.OptimizeResult:
    lo, hi = _bounds(problem.names, max_delay)
    x0 = np.clip(_start_points(problem, max_delay, tau_hint), lo + 1e-9 * (hi - lo), hi - 1e-9 * (hi - lo))
    res = scipy.optimize.least_squares(
        problem.residual,
        x0,
        bounds=(lo, hi),
        method="trf",
        x_scale="jac",
        xtol=1e-10,
        ftol=1e-10,
        max_nfev=400,
    )
    if not np.all(np.isfinite(res.x)):
        raise MethodFailure(f"{problem.order}-order fit diverged (non-finite parameters)")
    return res


def _std_devs(res: scipy.optimize.OptimizeResult, n: int, on_bound: np.ndarray) -> np.ndarray:
    """Parameter standard deviations from ``J^T J`` at the optimum.

    The residuals of an output-error fit are strongly autocorrelated, which makes
    the textbook ``s^2 (J^T J)^-1`` far too optimistic; it is scaled by the
    variance inflation ``(1 + rho) / (1 - rho)`` of an AR(1) process with the
    residuals' lag-one autocorrelation ``rho``. Parameters on a bound (``on_bound``,
    e.g. a delay of 0) are held fixed there: they get NaN and leave the others'
    covariance alone.
    """
    r, J = res.fun, res.jac
    free = ~on_bound
    std = np.full(J.shape[1], np.nan)
    if not free.any():
        return std
    Jf = J[:, free]
    s2 = float(r @ r) / max(n - Jf.shape[1], 1)
    rho = float(np.clip(np.corrcoef(r[:-1], r[1:])[0, 1], 0.0, 0.99)) if n > 3 and np.std(r) > 0 else 0.0
    cov = np.linalg.pinv(Jf.T @ Jf) * s2 * (1 + rho) / (1 - rho)
    std[free] = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    return std


def fit_model(
    order: int,
    cmd: np.ndarray,
    y: np.ndarray,
    dt: float,
    *,
    fit_delay: bool = False,
    max_delay_s: float = 0.3,
    validation_fraction: float = 0.3,
    tau_hint: float | None = None,
    min_excitation_deg: float = 0.0,
) -> ModelFit:
    """Fit Eq. 3 (``order=1``) or Eq. 4 (``order=2``) to one axis by output-error least squares.

    Parameters
    ----------
    order : int
        1 or 2.
    cmd, y : ndarray, shape (n,)
        Command and measured attitude on a uniform grid [rad].
    dt : float
        Grid spacing [s].
    fit_delay : bool
        Also fit a pure input delay in ``[0, max_delay_s]`` [s].
    validation_fraction : float
        Share of the samples, at the end, for the cross-validation refit.
    tau_hint : float, optional
        A first-order time constant that seeds the second-order start grid [s].
    min_excitation_deg : float
        Command standard deviation the held-back part needs to be validated on [deg];
        below it the validation VAF is NaN and ``validation_note`` says why (a VAF on an
        unexcited part measures noise, not the model).

    Returns
    -------
    ModelFit
    """
    if order not in (1, 2):
        raise ValueError(f"order must be 1 or 2, got {order}")
    n = len(y)
    problem = _AxisProblem(order, cmd, y, dt, fit_delay)
    res = _solve(problem, max_delay_s, tau_hint)
    sim = problem.simulate(res.x)
    lo, hi = _bounds(problem.names, max_delay_s)
    on_bound = (res.x <= lo + 1e-6 * (hi - lo)) | (res.x >= hi - 1e-6 * (hi - lo))
    std = _std_devs(res, n, on_bound)
    at_bound = tuple(name for name, b in zip(problem.names, on_bound, strict=True) if b and name != "delay")
    params = {name: float(v) for name, v in zip(problem.names, res.x, strict=True)}
    params.setdefault("delay", 0.0)
    # Cross-validation: refit on the first part, run that model freely over the whole window
    # (so the held-back part starts from the model's own state) and score the held-back part.
    split = round(n * (1.0 - validation_fraction))
    vaf_v = nrmse_v = float("nan")
    note = ""
    held_std = math.degrees(float(np.std(cmd[split:]))) if n - split >= 2 else 0.0
    if not (split >= 20 and n - split >= 20):
        note = f"held-back part of {n - split} samples too short to validate on"
    elif held_std < min_excitation_deg:
        note = (
            f"held-back part (last {validation_fraction:.0%} of the window) not excited: command std "
            f"{held_std:.2f} deg below {min_excitation_deg:.2f} deg, so no validation VAF"
        )
    else:
        est = _AxisProblem(order, cmd[:split], y[:split], dt, fit_delay)
        res_e = _solve(est, max_delay_s, tau_hint)
        full = _AxisProblem(order, cmd, y, dt, fit_delay)
        sim_v = full.simulate(res_e.x)[split:]
        vaf_v, nrmse_v = vaf(y[split:], sim_v), nrmse(y[split:], sim_v)
    return ModelFit(
        order=order,
        params=params,
        std={name: float(s) for name, s in zip(problem.names, std, strict=True)},
        vaf=vaf(y, sim),
        nrmse=nrmse(y, sim),
        vaf_validation=vaf_v,
        nrmse_validation=nrmse_v,
        explained=_explained(y, cmd, sim),
        at_bound=at_bound,
        converged=bool(res.status > 0),
        simulated=sim,
        validation_note=note,
    )


def _gate(fit: ModelFit, options: IdentifyOptions) -> str:
    """Why a fit's parameters should not be used ("" if they can)."""
    if not fit.converged:
        return "least squares stopped at its evaluation limit without converging"
    if not math.isfinite(fit.vaf) or fit.vaf < options.min_vaf:
        return f"VAF {fit.vaf:.2f} below {options.min_vaf:.2f}"
    if fit.explained < options.min_explained:
        return (
            f"model explains {max(fit.explained, -9.99):.2f} of the error left by attitude = command "
            f"(needs {options.min_explained:.2f}): no lag to identify (does the setpoint follow the attitude?)"
        )
    if "xi" in fit.at_bound and fit.params["xi"] >= _BOUNDS["xi"][1] * 0.999:
        return "xi at its upper bound: the response is first-order-like, Eq. 4 cannot be identified from it"
    if fit.at_bound:
        return f"{', '.join(fit.at_bound)} at the search bound (model structure does not fit)"
    loose = [k for k, v in fit.params.items() if k != "delay" and fit.std[k] > options.max_rel_std * abs(v)]
    if loose:
        k = loose[0]
        return f"{k} poorly determined ({fit.params[k]:.3g} +- {fit.std[k]:.2g})"
    return ""


def fit_axis(name: str, cmd: np.ndarray, y: np.ndarray, dt: float, options: IdentifyOptions) -> AxisFit:
    """Fit both models to one axis, or skip it when the command barely moves.

    Parameters
    ----------
    name : str
        Axis name.
    cmd, y : ndarray, shape (n,)
        Command and measured attitude [rad].
    dt : float
        Grid spacing [s].
    options : IdentifyOptions

    Returns
    -------
    AxisFit
    """
    excitation = math.degrees(float(np.std(cmd)))
    if excitation < options.min_excitation_deg:
        why = f"command std {excitation:.2f} deg below {options.min_excitation_deg:.2f} deg (too little excitation)"
        return AxisFit(name, excitation, None, None, False, False, why, why)
    kw = dict(
        fit_delay=options.fit_delay,
        max_delay_s=options.max_delay_s,
        validation_fraction=options.validation_fraction,
        min_excitation_deg=options.min_excitation_deg,
    )
    f1 = fit_model(1, cmd, y, dt, **kw)  # type: ignore[arg-type]
    f2 = fit_model(2, cmd, y, dt, tau_hint=f1.params["tau"], **kw)  # type: ignore[arg-type]
    r1, r2 = _gate(f1, options), _gate(f2, options)
    return AxisFit(name, excitation, f1, f2, not r1, not r2, r1, r2)


def identify(
    log: AttitudeLog,
    window: tuple[float, float] | None = None,
    options: IdentifyOptions | None = None,
    preset: str = "friends-hexacopter",
    *,
    base: str | Path | None = None,
    drag_data: DragData | None = None,
    drag_options: DragOptions | None = None,
) -> Identification:
    """Identify the first- and second-order inner-loop models of all three axes, and the drag.

    Parameters
    ----------
    log : AttitudeLog
        From :func:`load_log`.
    window : (start, end), optional
        Fitting window [s since the log start]; default :func:`select_window`.
    options : IdentifyOptions, optional
    preset : str
        Vehicle preset whose values are kept for unidentified axes.
    base : str or Path, optional
        The vehicle the identified models apply to, instead of ``preset``: a preset
        name or a vehicle file (its airframe and limits are kept; its attitude
        values stand in for unidentified axes).
    drag_data : DragData, optional
        The log's data for the rotor-drag estimate (:func:`fit_drag`, over an explicit
        ``window`` or its own airborne stretch); None: no drag estimate.
    drag_options : DragOptions, optional

    Returns
    -------
    Identification

    Raises
    ------
    InputError
        Unknown preset, a window outside the log or too short, no airborne part,
        or a window in which no axis is excited.
    """
    opt = options or IdentifyOptions()
    base_name, base_params = _resolve_base(preset if base is None else base)
    drag = None if drag_data is None else fit_drag(drag_data, window, drag_options)
    if window is None:
        window = select_window(log, opt)
    else:
        a, b = window
        lo, hi = float(log.t[0]), float(log.t[-1])
        if b <= lo or a >= hi:
            raise InputError(
                f"{log.source}: window {a:g}:{b:g} s lies outside the log ({lo:.1f}..{hi:.1f} s)"
            )
    part = log.between(*window)
    if len(part.t) < 2 or part.duration < opt.min_window_s:
        raise InputError(
            f"{log.source}: window {window[0]:g}:{window[1]:g} s holds {max(part.duration, 0):.1f} s of data; "
            f"needs at least {opt.min_window_s:.1f} s"
        )
    window = (float(part.t[0]), float(part.t[-1]))
    axes = {name: fit_axis(name, part.cmd[:, i], part.att[:, i], part.dt, opt) for i, name in enumerate(AXES)}
    if all(ax.first_order is None for ax in axes.values()):
        worst = max(ax.excitation_deg for ax in axes.values())
        raise InputError(
            f"{log.source}: no excitation in window {window[0]:.1f}:{window[1]:.1f} s: largest command std "
            f"{worst:.2f} deg, needs {opt.min_excitation_deg:.2f} deg"
        )
    complete = all(ax.identified_first and ax.identified_second for ax in axes.values())
    return Identification(
        status="ok" if complete else "partial",
        window_s=window,
        axes=axes,
        log=part,
        preset=base_name,
        options=opt,
        base_params=base_params,
        drag=drag,
    )


def _resolve_base(base: str | Path) -> tuple[str, VehicleParams]:
    """``(as given, parameters)`` of a base vehicle: a preset name or a vehicle file."""
    text = str(base)
    if text in PRESETS:
        return text, PRESETS[text]
    path = Path(text).expanduser()
    if isinstance(base, Path) or path.suffix.lower() in (".yaml", ".yml") or path.exists():
        return text, load_vehicle_file(path)
    raise InputError(
        f"unknown vehicle preset {text!r}; known: {', '.join(sorted(PRESETS))} (or give a vehicle YAML file)"
    )
