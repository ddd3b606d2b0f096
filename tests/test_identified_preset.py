"""The preset's inner-loop models are those of the simulated vehicle.

The paper identified its first- and second-order attitude models (Eq. 3, 4)
from the Gazebo/PX4 vehicle; we do the same with our autopilot + 6-DOF plant:
random attitude steps, identification with ``sysid``, and a comparison with the
values stored in the ``friends-hexacopter`` preset.
"""

from __future__ import annotations

import numpy as np
import pytest

from terrainflight.sim.experiments import attitude_response, identification_command
from terrainflight.vehicles import sysid
from terrainflight.vehicles.params import FRIENDS_HEXACOPTER as P
from terrainflight.vehicles.params import FRIENDS_PAPER

AXES = ("roll", "pitch", "yaw")


@pytest.fixture(scope="module")
def validation_response():
    # a different seed from the one the preset was identified with: fresh data
    return attitude_response(P, identification_command(40.0, seed=7), 40.0, rate_hz=100.0)


def test_identification_reproduces_the_preset(validation_response):
    fit = sysid.identify(validation_response.attitude_log())
    for i, axis in enumerate(AXES):
        ax = fit.axes[axis]
        assert ax.identified_first and ax.identified_second, axis
        first, second = ax.first_order.params, ax.second_order.params
        assert first["tau"] == pytest.approx(P.mpc_attitude.tau[i], rel=0.05), axis
        if axis != "yaw":  # the preset's yaw gain is 1 by design (see vehicle.py)
            assert first["K"] == pytest.approx(P.mpc_attitude.K[i], rel=0.05), axis
        assert second["omega"] == pytest.approx(P.planner_attitude.omega[i], rel=0.05), axis
        assert second["xi"] == pytest.approx(P.planner_attitude.xi[i], rel=0.08), axis
        assert second["K"] == pytest.approx(P.planner_attitude.K[i], rel=0.05), axis


def _vaf(y: np.ndarray, yhat: np.ndarray) -> float:
    return 1.0 - float(np.var(y - yhat) / np.var(y))


def test_preset_models_reproduce_the_simulated_response(validation_response):
    """Simulate Eq. 3 and Eq. 4 with the preset's constants on the logged commands:
    both must explain the 6-DOF response (VAF >= 0.97); the paper's Table 1 values,
    which are too slow for this loop, explain it clearly worse on roll and pitch."""
    log = validation_response.attitude_log()
    dt = float(log.t[1] - log.t[0])
    for i, axis in enumerate(AXES):
        cmd, y = log.cmd[:, i], log.att[:, i]
        first = sysid.simulate_first_order(cmd, y[0], dt, P.mpc_attitude.K[i], P.mpc_attitude.tau[i])
        second = sysid.simulate_second_order(
            cmd, y[0], 0.0, dt, P.planner_attitude.K[i], P.planner_attitude.omega[i], P.planner_attitude.xi[i]
        )
        assert _vaf(y, first) >= 0.97, axis
        assert _vaf(y, second) >= 0.97, axis
        if axis != "yaw":
            pa = FRIENDS_PAPER.planner_attitude
            paper = sysid.simulate_second_order(cmd, y[0], 0.0, dt, pa.K[i], pa.omega[i], pa.xi[i])
            assert _vaf(y, paper) < _vaf(y, second) - 0.02, axis


@pytest.mark.slow
def test_identification_reproduces_the_x500_preset():
    """The x500-quad's attitude models are those of its simulated autopilot + plant (fresh data)."""
    from terrainflight.vehicles.params import X500_QUAD as Q

    fit = sysid.identify(attitude_response(Q, identification_command(40.0, seed=7), 40.0).attitude_log())
    for i, axis in enumerate(AXES):
        first, second = fit.axes[axis].first_order.params, fit.axes[axis].second_order.params
        assert first["tau"] == pytest.approx(Q.mpc_attitude.tau[i], rel=0.06), axis
        assert second["omega"] == pytest.approx(Q.planner_attitude.omega[i], rel=0.06), axis
        assert second["xi"] == pytest.approx(Q.planner_attitude.xi[i], rel=0.08), axis
