"""PX4's parameter table for what the SITL models: names, PX4's defaults, types, ranges.

Each entry is a PX4 parameter the SITL's behaviour follows (the mission and
RTL setpoint generator, offboard, take-off, land, battery). Values are PX4's
multicopter defaults (``rc.mc_defaults`` where it overrides the generic one,
e.g. ``NAV_ACC_RAD`` 2 m) except ``MPC_THR_HOVER`` (the airframe's) and
``COM_OF_LOSS_T``. ``PARAM_SET`` outside the range, or not finite, is refused:
the value stays and ``PARAM_VALUE`` answers with it (PX4 clamps nothing over
MAVLink either; it stores what it gets, which for NaN would break the
controllers, so the SITL keeps the old value and logs the refusal).

:class:`ParamServer` is the parameter microservice over the table
(``PARAM_REQUEST_READ`` / ``_LIST``, ``PARAM_SET``); :func:`auto_limits` reads
the automatic modes' limits from it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from terrainflight.link.px4 import for_autopilot, mavlink, param_value_from_wire, param_value_to_wire
from terrainflight.sim.mission_mode import AutoLimits

M = mavlink
INT32 = M.MAV_PARAM_TYPE_INT32
REAL32 = M.MAV_PARAM_TYPE_REAL32


@dataclass
class Param:
    """One parameter the SITL serves.

    Parameters
    ----------
    value : float
    type : int
        ``MAV_PARAM_TYPE_*`` (INT32 travels bytewise, as on PX4).
    lo, hi : float
        Accepted range of ``PARAM_SET``.
    """

    value: float
    type: int = REAL32
    lo: float = -math.inf
    hi: float = math.inf

    def accepts(self, value: float) -> bool:
        """Whether ``value`` is finite, in range and (for INT32) whole."""
        if not math.isfinite(value) or not self.lo <= value <= self.hi:
            return False
        return self.type != INT32 or float(value).is_integer()


def px4_params(hover_thrust: float, disarm_preflight_s: float) -> dict[str, Param]:
    """The table, in the order ``PARAM_REQUEST_LIST`` sends it.

    Parameters
    ----------
    hover_thrust : float
        ``MPC_THR_HOVER``: normalized thrust that hovers [-].
    disarm_preflight_s : float
        ``COM_DISARM_PRFLT`` [s].
    """
    return {
        "MPC_THR_HOVER": Param(round(hover_thrust, 4), lo=0.05, hi=0.95),
        "COM_OF_LOSS_T": Param(1.0, lo=0.0, hi=60.0),
        "COM_OBL_RC_ACT": Param(0, INT32, lo=0, hi=7),
        "COM_DISARM_PRFLT": Param(disarm_preflight_s, lo=-1.0, hi=20.0),
        "COM_DISARM_LAND": Param(2.0, lo=-1.0, hi=20.0),
        "MIS_TAKEOFF_ALT": Param(2.5, lo=0.0, hi=80.0),
        "NAV_ACC_RAD": Param(2.0, lo=0.05, hi=200.0),
        "NAV_MC_ALT_RAD": Param(0.8, lo=0.05, hi=200.0),
        "MPC_XY_CRUISE": Param(5.0, lo=0.1, hi=20.0),
        "MPC_XY_VEL_MAX": Param(12.0, lo=0.1, hi=20.0),
        "MPC_Z_V_AUTO_UP": Param(3.0, lo=0.1, hi=8.0),
        "MPC_Z_V_AUTO_DN": Param(1.5, lo=0.1, hi=4.0),
        "MPC_Z_VEL_MAX_UP": Param(3.0, lo=0.1, hi=8.0),
        "MPC_Z_VEL_MAX_DN": Param(1.5, lo=0.1, hi=4.0),
        "MPC_ACC_HOR": Param(3.0, lo=1.0, hi=15.0),
        "MPC_ACC_UP_MAX": Param(4.0, lo=1.0, hi=15.0),
        "MPC_ACC_DOWN_MAX": Param(3.0, lo=1.0, hi=15.0),
        "MPC_JERK_AUTO": Param(4.0, lo=1.0, hi=80.0),
        "MPC_YAWRAUTO_MAX": Param(45.0, lo=5.0, hi=360.0),
        "MPC_TKO_SPEED": Param(1.5, lo=1.0, hi=5.0),
        "MPC_LAND_SPEED": Param(0.7, lo=0.6, hi=4.0),
        "RTL_RETURN_ALT": Param(60.0, lo=0.0, hi=150.0),
        "RTL_DESCEND_ALT": Param(30.0, lo=2.0, hi=100.0),
        "BAT1_N_CELLS": Param(4, INT32, lo=1, hi=16),
        "SYS_FAILURE_EN": Param(0, INT32, lo=0, hi=1),
    }


def auto_limits(params: dict[str, Param]) -> AutoLimits:
    """The automatic modes' speed, acceleration, jerk and acceptance limits from PX4's parameters."""
    p = {k: float(v.value) for k, v in params.items()}
    return AutoLimits(
        cruise_mps=p["MPC_XY_CRUISE"],
        vel_max_xy=p["MPC_XY_VEL_MAX"],
        vel_up=p["MPC_Z_V_AUTO_UP"],
        vel_down=p["MPC_Z_V_AUTO_DN"],
        vel_max_up=p["MPC_Z_VEL_MAX_UP"],
        vel_max_down=p["MPC_Z_VEL_MAX_DN"],
        acc_hor=p["MPC_ACC_HOR"],
        acc_up=p["MPC_ACC_UP_MAX"],
        acc_down=p["MPC_ACC_DOWN_MAX"],
        jerk=p["MPC_JERK_AUTO"],
        yaw_rate=math.radians(p["MPC_YAWRAUTO_MAX"]),
        acceptance_m=p["NAV_ACC_RAD"],
        alt_acceptance_m=p["NAV_MC_ALT_RAD"],
    )


class ParamServer:
    """The parameter microservice: ``PARAM_REQUEST_READ`` / ``_LIST`` and ``PARAM_SET`` over a table.

    Parameters
    ----------
    table : dict of str to Param
        The parameters, in the order ``PARAM_REQUEST_LIST`` sends them (changed in place).
    on_change : callable
        ``on_change()`` after a ``PARAM_SET`` was stored.
    refuse : callable
        ``refuse(kind, detail)`` for a ``PARAM_SET`` that is not finite or out of range.
    """

    def __init__(
        self,
        table: dict[str, Param],
        on_change: Callable[[], None],
        refuse: Callable[[str, str], None],
    ) -> None:
        self.table = table
        self.on_change = on_change
        self.refuse = refuse

    def handle(self, link: Any, msg: Any) -> bool:
        """Serve one message if it belongs to the parameter protocol; whether it did."""
        kind = msg.get_type()
        if kind not in ("PARAM_REQUEST_READ", "PARAM_REQUEST_LIST", "PARAM_SET"):
            return False
        if not for_autopilot(msg):
            return True
        if kind == "PARAM_REQUEST_READ":
            name = msg.param_id
            names = list(self.table)
            if 0 <= msg.param_index < len(names):
                name = names[msg.param_index]
            if name in self.table:
                self.send_value(link, name)
        elif kind == "PARAM_REQUEST_LIST":
            for name in self.table:
                self.send_value(link, name)
        elif msg.param_id in self.table:
            prm = self.table[msg.param_id]
            value = param_value_from_wire(float(msg.param_value), prm.type)
            if prm.accepts(value):
                prm.value = value
                self.on_change()
            else:
                self.refuse("param", f"PARAM_SET {msg.param_id} = {value!r}: not finite or out of range")
            self.send_value(link, msg.param_id)
        return True

    def send_value(self, link: Any, name: str) -> None:
        """``PARAM_VALUE`` of one parameter (with its index and the table's size)."""
        names = list(self.table)
        prm = self.table[name]
        link.mav.param_value_send(
            name.encode(), param_value_to_wire(prm.value, prm.type), prm.type, len(names), names.index(name)
        )
