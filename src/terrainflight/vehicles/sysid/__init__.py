"""Identification of the attitude inner-loop models from flight logs.

The MPC uses a first-order model per attitude axis (Eq. 3,
``eta_dot = (K eta_cmd - eta) / tau``) and the planner and EKF a second-order one
(Eq. 4, ``eta_ddot = -2 xi omega eta_dot + omega^2 (K eta_cmd - eta)``). This package
fits both, per axis, to a flight log by output-error least squares: the model is
simulated with the logged attitude setpoints, and the parameters (optionally with a
pure input delay) minimize the difference between simulated and logged attitude.

Pipeline
--------
1. :func:`load_log` (:mod:`.logs`) reads a PX4 ULog or a plain CSV log and puts
   setpoints and attitude onto one uniform grid (:class:`AttitudeLog`).
2. :func:`select_window` (:mod:`.window`) picks the longest airborne stretch (from
   ``vehicle_land_detected``, or from the thrust setpoint when that topic is
   missing), minus margins after take-off and before landing.
3. :func:`identify` (:mod:`.fit`) fits each axis (:func:`fit_axis`) with the models
   of :mod:`.models`, computes VAF and NRMSE, parameter standard deviations from the
   Jacobian at the optimum, and a cross-validation (refit on the first part of the
   window, evaluate on the held-back rest); :class:`Identification` (:mod:`.results`)
   turns the result into the ``vehicle:`` mapping of a mission file.
4. :func:`fit_drag` (:mod:`.drag`) estimates the lumped rotor-drag coefficient (with a
   steady wind) by linear least squares on the body-plane specific force, from a ULog
   (:func:`read_drag_ulog`) or a flight folder's log (:class:`DragData`), and refuses when
   the log cannot excite it; :func:`identify` runs it when given the data.

Numerics here never import matplotlib: the figure of a fit is
:func:`terrainflight.io.sysid_figures.plot_fit`, and the command line's whole path
(log in, vehicle file, JSON report and plot out) is
:func:`terrainflight.io.identify.run_identify`.
"""

from terrainflight.vehicles.sysid.drag import (
    DRAG_ULOG_TOPICS,
    DragData,
    DragFit,
    DragOptions,
    fit_drag,
    read_drag_ulog,
)
from terrainflight.vehicles.sysid.fit import fit_axis, fit_model, identify, nrmse, vaf
from terrainflight.vehicles.sysid.logs import (
    AXES,
    CSV_COLUMNS,
    ULOG_TOPICS,
    AttitudeLog,
    attitude_log_from_columns,
    load_log,
    read_csv,
    read_ulog,
    write_csv_log,
)
from terrainflight.vehicles.sysid.models import (
    FIRST_ORDER_PARAMS,
    SECOND_ORDER_PARAMS,
    delayed,
    simulate_first_order,
    simulate_second_order,
)
from terrainflight.vehicles.sysid.results import AxisFit, Identification, IdentifyOptions, ModelFit
from terrainflight.vehicles.sysid.window import parse_window, select_window

__all__ = [
    "AXES",
    "CSV_COLUMNS",
    "DRAG_ULOG_TOPICS",
    "FIRST_ORDER_PARAMS",
    "SECOND_ORDER_PARAMS",
    "ULOG_TOPICS",
    "AttitudeLog",
    "AxisFit",
    "DragData",
    "DragFit",
    "DragOptions",
    "Identification",
    "IdentifyOptions",
    "ModelFit",
    "attitude_log_from_columns",
    "delayed",
    "fit_axis",
    "fit_drag",
    "fit_model",
    "identify",
    "load_log",
    "nrmse",
    "parse_window",
    "read_csv",
    "read_drag_ulog",
    "read_ulog",
    "select_window",
    "simulate_first_order",
    "simulate_second_order",
    "vaf",
    "write_csv_log",
]
