"""Options and result types of the identification: what :func:`identify` takes and returns.

:class:`IdentifyOptions` holds the settings of the window selection, the fits and
the quality gate; :class:`ModelFit`, :class:`AxisFit` and :class:`Identification`
the fitted models, and :class:`Identification` turns them into the ``vehicle:``
mapping of a mission file, the vehicle parameter file and its JSON report.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np

from terrainflight._util.files import atomic_write_text
from terrainflight._util.jsonio import jsonable
from terrainflight.errors import InputError
from terrainflight.vehicles.params import PRESETS, VehicleParams, resolve_vehicle
from terrainflight.vehicles.sysid.logs import AXES, AttitudeLog
from terrainflight.vehicles.sysid.models import FIRST_ORDER_PARAMS, SECOND_ORDER_PARAMS


class DragEstimate(Protocol):
    """What the identification's result reads of the rotor-drag estimate (the fields and methods
    of :class:`~terrainflight.vehicles.sysid.drag.DragFit`; a protocol here, since ``drag``
    builds on the windows of the log that in turn use this module)."""

    @property
    def accepted(self) -> bool: ...
    @property
    def reason(self) -> str: ...
    @property
    def drag_coefficient(self) -> float: ...
    @property
    def ci95(self) -> tuple[float, float]: ...
    @property
    def wind_mps(self) -> Any: ...
    @property
    def wind_fitted(self) -> bool: ...
    def summary(self) -> dict[str, Any]: ...
    def summary_line(self) -> str: ...


@dataclass(frozen=True)
class IdentifyOptions:
    """Settings of :func:`identify` (units in the names).

    Attributes
    ----------
    fit_delay : bool
        Fit a pure input delay alongside each model; otherwise the delay is 0 and
        its effect is absorbed by the lag (what the delay-free MPC model needs).
    max_delay_s : float
        Upper bound of the fitted delay [s].
    validation_fraction : float
        Share of the window, at its end, held back for cross-validation [-].
    min_excitation_deg : float
        Smallest standard deviation of an axis' command for it to be fitted [deg].
    min_vaf : float
        Smallest variance-accounted-for of a fit whose parameters are used [-].
    min_explained : float
        Smallest share of the error of the trivial prediction ``attitude = command``
        that a used model must explain (:attr:`ModelFit.explained`) [-].
    max_rel_std : float
        Largest standard deviation of a used parameter relative to its value [-].
    takeoff_margin_s, landing_margin_s : float
        Margins cut from the airborne stretch after take-off and before landing [s].
    block_s, quiet_fraction : float
        Block length [s] and relative command level [-] that trim quiet ends off the
        automatic window (:func:`select_window`).
    min_window_s : float
        Shortest usable window [s].
    rate_hz : float or None
        Grid rate of the resampled log; default: the rate of the attitude topic [Hz].
    """

    fit_delay: bool = False
    max_delay_s: float = 0.3
    validation_fraction: float = 0.3
    min_excitation_deg: float = 0.5
    min_vaf: float = 0.5
    min_explained: float = 0.3
    max_rel_std: float = 1.0
    takeoff_margin_s: float = 2.5
    landing_margin_s: float = 1.0
    block_s: float = 2.0
    quiet_fraction: float = 0.25
    min_window_s: float = 3.0
    rate_hz: float | None = None

    def __post_init__(self) -> None:
        if not 0.0 < self.validation_fraction < 0.9:
            raise InputError(f"validation_fraction must be in (0, 0.9), got {self.validation_fraction}")
        if self.max_delay_s <= 0:
            raise InputError(f"max_delay_s must be positive, got {self.max_delay_s}")
        if self.rate_hz is not None and self.rate_hz <= 0:
            raise InputError(f"rate_hz must be positive, got {self.rate_hz}")


@dataclass(frozen=True)
class ModelFit:
    """One model fitted to one axis.

    Attributes
    ----------
    order : int
        1 (K, tau) or 2 (K, omega, xi).
    params : dict
        Fitted values: ``K`` [-], ``tau`` [s] or ``omega`` [rad/s] and ``xi`` [-],
        and ``delay`` [s] (0 when not fitted).
    std : dict
        Standard deviation of each fitted parameter, from the Jacobian at the
        optimum, inflated for the residuals' autocorrelation (same units).
    vaf : float
        Variance accounted for on the whole window, ``1 - var(e) / var(y)`` [-].
    nrmse : float
        ``rms(e) / std(y)`` on the whole window [-].
    vaf_validation : float
        VAF on the held-back part of a refit on the first part (NaN if too short).
    nrmse_validation : float
        NRMSE on the held-back part of that refit.
    explained : float
        ``1 - SSE / SSE_0``: the share of the squared error of the trivial
        prediction ``attitude = command`` (SSE_0) that the model removes [-].
    at_bound : tuple of str
        Parameters that ended on a search bound (a sign of a poor model).
    converged : bool
        Whether the least-squares solver met its tolerances (not its evaluation limit).
    simulated : ndarray, shape (n,)
        The model's response over the window with the fitted parameters [rad].
    validation_note : str
        Why ``vaf_validation`` is NaN: the held-back part is too short, or its command
        does not move enough to validate anything ("" when it was computed).
    """

    order: int
    params: dict[str, float]
    std: dict[str, float]
    vaf: float
    nrmse: float
    vaf_validation: float
    nrmse_validation: float
    explained: float
    at_bound: tuple[str, ...]
    converged: bool
    simulated: np.ndarray = field(repr=False)
    validation_note: str = ""
    """Why there is no validation VAF ("" when there is one)."""

    def summary(self, detail: bool = False) -> dict[str, Any]:
        """The JSON entry of this fit: parameters, ``delay`` and ``vaf``.

        With ``detail``, also ``nrmse``, ``vaf_validation``, ``nrmse_validation``,
        ``explained``, ``at_bound`` and ``std`` (per fitted parameter).
        """
        names = FIRST_ORDER_PARAMS if self.order == 1 else SECOND_ORDER_PARAMS
        out: dict[str, Any] = {k: _num(self.params[k]) for k in names}
        out["delay"] = _num(self.params["delay"])
        out["vaf"] = _num(self.vaf)
        if detail:
            out["nrmse"] = _num(self.nrmse)
            out["vaf_validation"] = _num(self.vaf_validation)
            if self.validation_note:
                out["validation_note"] = self.validation_note
            out["nrmse_validation"] = _num(self.nrmse_validation)
            out["explained"] = _num(self.explained)
            out["at_bound"] = list(self.at_bound)
            out["converged"] = self.converged
            out["std"] = {k: _num(v) for k, v in self.std.items()}
        return out


@dataclass(frozen=True)
class AxisFit:
    """Both models of one axis and whether their parameters are used.

    Attributes
    ----------
    axis : str
        ``roll``, ``pitch`` or ``yaw``.
    excitation_deg : float
        Standard deviation of the axis' command over the window [deg].
    first_order, second_order : ModelFit or None
        None when the axis was not fitted (too little excitation).
    identified_first, identified_second : bool
        Whether each model passed the quality gate (VAF, bounds).
    reason_first, reason_second : str
        Why a model was rejected ("" when it was not).
    """

    axis: str
    excitation_deg: float
    first_order: ModelFit | None
    second_order: ModelFit | None
    identified_first: bool
    identified_second: bool
    reason_first: str = ""
    reason_second: str = ""


@dataclass(frozen=True)
class Identification:
    """Result of :func:`identify`.

    Attributes
    ----------
    status : str
        ``ok`` (every axis identified with both models) or ``partial``.
    window_s : tuple of float
        Fitting window ``(start, end)`` [s since the log start].
    axes : dict of str to AxisFit
    log : AttitudeLog
        The samples of the window.
    preset : str
        The base vehicle as given: a preset name or the path of a vehicle file; its
        values stand in for unidentified axes, and its airframe and limits are the
        identified vehicle's.
    options : IdentifyOptions
    base_params : VehicleParams
        The base vehicle, resolved.
    drag : DragEstimate or None
        The rotor-drag estimate (:func:`~terrainflight.vehicles.sysid.drag.fit_drag`); None
        when the log holds no data for it (a CSV log).
    """

    status: Literal["ok", "partial"]
    window_s: tuple[float, float]
    axes: dict[str, AxisFit]
    log: AttitudeLog
    preset: str
    options: IdentifyOptions
    base_params: VehicleParams
    drag: DragEstimate | None = None

    def to_json(self, detail: bool = False) -> dict[str, Any]:
        """``{"roll": {"first_order": {...}, "second_order": {...}}, ..., "window_s": [a, b]}``.

        Exactly the structure of issue 6: first-order entries ``K, tau, delay, vaf``,
        second-order entries ``K, omega, xi, delay, vaf``; a model that was not fitted
        is ``null``. With ``detail`` (the ``*_fit.json`` report beside the vehicle
        file) every entry also carries the quality figures and standard deviations
        of :meth:`ModelFit.summary`, whether it was ``used`` and why not, plus
        ``status``, ``log``, ``grid_hz``, ``preset``, ``options`` and ``drag`` (the
        rotor-drag estimate, :meth:`~terrainflight.vehicles.sysid.drag.DragFit.summary`,
        or null) at the top.
        """
        out: dict[str, Any] = {}
        for name in AXES:
            ax = self.axes[name]
            entry: dict[str, Any] = {}
            for key, fit, used, reason in (
                ("first_order", ax.first_order, ax.identified_first, ax.reason_first),
                ("second_order", ax.second_order, ax.identified_second, ax.reason_second),
            ):
                if fit is None:
                    entry[key] = {"used": False, "reason": reason} if detail else None
                    continue
                entry[key] = fit.summary(detail)
                if detail:
                    entry[key].update(used=used, reason=reason)
            if detail:
                entry["excitation_deg"] = _num(ax.excitation_deg)
            out[name] = entry
        out["window_s"] = [round(self.window_s[0], 3), round(self.window_s[1], 3)]
        if detail:
            out["status"] = self.status
            out["log"] = str(self.log.source)
            out["grid_hz"] = _num(1.0 / self.log.dt)
            out["preset"] = self.preset
            out["options"] = {k: getattr(self.options, k) for k in self.options.__dataclass_fields__}
            out["drag"] = None if self.drag is None else self.drag.summary()
        return out

    def kept_from_preset(self) -> list[str]:
        """One line per (axis, model) whose preset value is kept, with the reason."""
        lines = []
        kept = "preset value kept" if self.preset in PRESETS else "base vehicle's value kept"
        for name in AXES:
            ax = self.axes[name]
            if not ax.identified_first:
                lines.append(f"{name} first order (mpc_attitude): {ax.reason_first}; {kept}")
            if not ax.identified_second:
                lines.append(f"{name} second order (planner_attitude): {ax.reason_second}; {kept}")
        if self.drag is not None and not self.drag.accepted:
            lines.append(f"drag_coefficient: {self.drag.reason}; {kept}")
        return lines

    def validation_notes(self) -> list[str]:
        """One line per axis whose validation VAF could not be computed, with the reason."""
        lines = []
        for name in AXES:
            f1 = self.axes[name].first_order
            if f1 is not None and f1.validation_note:
                lines.append(f"{name}: {f1.validation_note}")
        return lines

    def summary_lines(self) -> list[str]:
        """A short human-readable table of the fits, one line per axis and model."""
        a, b = self.window_s
        lines = [f"window {a:.2f}-{b:.2f} s ({len(self.log.t)} samples at {1 / self.log.dt:.1f} Hz)"]
        for name in AXES:
            ax = self.axes[name]
            if ax.first_order is None or ax.second_order is None:
                lines.append(f"  {name:<5}  not fitted: {ax.reason_first}")
                continue
            f1, f2 = ax.first_order, ax.second_order
            p1, p2 = f1.params, f2.params
            lines.append(
                f"  {name:<5}  1st  K {p1['K']:.3f}  tau {p1['tau']:.3f} s  delay {p1['delay']:.3f} s"
                f"  VAF {f1.vaf:.3f} ({_val(f1)}){'' if ax.identified_first else '  [not used]'}"
            )
            lines.append(
                f"  {'':<5}  2nd  K {p2['K']:.3f}  omega {p2['omega']:.2f} rad/s  xi {p2['xi']:.3f}"
                f"  delay {p2['delay']:.3f} s  VAF {f2.vaf:.3f} ({_val(f2)})"
                f"{'' if ax.identified_second else '  [not used]'}"
            )
        if self.drag is not None:
            lines.append(self.drag.summary_line())
        return lines

    def base_spec(self, relative_to: str | Path | None = None) -> dict[str, str]:
        """``{preset: NAME}`` or ``{file: PATH}`` of the base; a file path relative to
        the folder ``relative_to`` when given (where the vehicle file goes)."""
        if self.preset in PRESETS:
            return {"preset": self.preset}
        path = Path(self.preset).expanduser().resolve()
        if relative_to is not None:
            return {"file": Path(os.path.relpath(path, Path(relative_to).resolve())).as_posix()}
        return {"file": path.as_posix()}

    def vehicle_spec(self, relative_to: str | Path | None = None) -> dict[str, Any]:
        """The mission-file ``vehicle`` mapping: the base plus the identified inner loops.

        The base (a preset or a vehicle file, see :meth:`base_spec`) brings the airframe
        and the limits; the file stores only what was identified on top of it (the base's
        values on axes that could not be identified, see :meth:`kept_from_preset`): the
        airframe's ``drag_coefficient`` only when the drag estimate was accepted.
        """
        base = self.base_params
        K1, tau = list(base.mpc_attitude.K), list(base.mpc_attitude.tau)
        K2, om, xi = (
            list(base.planner_attitude.K),
            list(base.planner_attitude.omega),
            list(base.planner_attitude.xi),
        )
        for i, name in enumerate(AXES):
            ax = self.axes[name]
            if ax.identified_first and ax.first_order is not None:
                K1[i], tau[i] = ax.first_order.params["K"], ax.first_order.params["tau"]
            if ax.identified_second and ax.second_order is not None:
                p = ax.second_order.params
                K2[i], om[i], xi[i] = p["K"], p["omega"], p["xi"]
        r = lambda v: [round(float(x), 4) for x in v]  # noqa: E731
        spec: dict[str, Any] = {
            **self.base_spec(relative_to),
            "name": f"{base.name} (identified from {Path(self.log.source).name})",
            "mpc_attitude": {"K": r(K1), "tau": r(tau)},
            "planner_attitude": {"K": r(K2), "omega": r(om), "xi": r(xi)},
        }
        if self.drag is not None and self.drag.accepted:
            spec["airframe"] = {"drag_coefficient": round(self.drag.drag_coefficient, 5)}
        return spec

    def vehicle_params(self) -> VehicleParams:
        """The base vehicle with the identified inner loops."""
        return resolve_vehicle(self.vehicle_spec())

    def vehicle_yaml(self, relative_to: str | Path | None = None) -> str:
        """Text of the vehicle parameter file, with a comment header on the fit.

        ``relative_to``: the folder the file goes to (a base file is referred to from there).
        """
        import yaml

        a, b = self.window_s
        head = [
            "Vehicle parameters identified by `terrainflight identify`",
            f"log: {Path(self.log.source).name}, window {a:.2f}-{b:.2f} s, grid {1 / self.log.dt:.1f} Hz",
            f"base: {self.preset} (airframe and limits; identified values below replace its attitude models"
            f"{' and its drag' if self.drag is not None and self.drag.accepted else ''})",
            "use in a mission file as   vehicle: {file: THIS_FILE.yaml}   (overrides may follow)",
        ]
        for name in AXES:
            ax = self.axes[name]
            f1, f2 = ax.first_order, ax.second_order
            if f1 is not None:
                head.append(
                    f"{name}: first order K={f1.params['K']:.4f} tau={f1.params['tau']:.4f} s "
                    f"delay={f1.params['delay']:.3f} s VAF={f1.vaf:.3f} ({_val(f1, 'validation')})"
                )
            if f2 is not None:
                p = f2.params
                head.append(
                    f"{name}: second order K={p['K']:.4f} omega={p['omega']:.3f} rad/s xi={p['xi']:.3f} "
                    f"delay={p['delay']:.3f} s VAF={f2.vaf:.3f} ({_val(f2, 'validation')})"
                )
        if self.drag is not None and self.drag.accepted:
            d = self.drag
            head.append(
                f"drag: c_d={d.drag_coefficient:.5f} s/m, 95 % [{d.ci95[0]:.5f}, {d.ci95[1]:.5f}], "
                f"wind {'fitted' if d.wind_fitted else 'given'} {d.wind_mps[0]:.2f}, {d.wind_mps[1]:.2f} m/s"
            )
        head += [f"NOT IDENTIFIED: {line}" for line in self.kept_from_preset()]
        head += [f"NOT VALIDATED: {line}" for line in self.validation_notes()]
        body = yaml.safe_dump(self.vehicle_spec(relative_to), sort_keys=False, default_flow_style=None)
        return "".join(f"# {line}\n" for line in head) + body

    def write_vehicle_file(self, path: str | Path) -> Path:
        """Write :meth:`vehicle_yaml` atomically (temp file, then rename)."""
        path = Path(path)
        atomic_write_text(path, self.vehicle_yaml(relative_to=path.parent))
        return path


def _val(fit: ModelFit, word: str = "val") -> str:
    """``val 0.987``, or ``val n/a`` with the reason folded into :meth:`Identification.validation_notes`."""
    return f"{word} {fit.vaf_validation:.3f}" if math.isfinite(fit.vaf_validation) else f"{word} n/a"


def _num(x: float) -> float | None:
    """A JSON-friendly float: rounded to 6 decimals, NaN as None (the one cleaner's rule)."""
    return jsonable(float(x), digits=6)
