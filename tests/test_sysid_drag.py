"""The rotor-drag estimate of `terrainflight identify` (vehicles/sysid/drag.py, issue 24 item 2).

Tiers: recovery of a simulated drag coefficient far from the preset's (3x and 1/3x) from the
flight folder of the project's own 6-DOF plant flying legs in several directions in a steady
wind with the estimate noise on, through `identify`; refusals (hover, an ill-conditioned
regressor, too little flight); the real PX4 logs beside the repository, each with its outcome.
"""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from terrainflight.app.cli import app
from terrainflight.config import SimulationConfig
from terrainflight.io.identify import read_flight_folder, run_identify
from terrainflight.sim import FlightLog, Offboard, PositionOffboard, Simulator, Wind
from terrainflight.vehicles import sysid
from terrainflight.vehicles.dynamics import hover_state, multirotor_state
from terrainflight.vehicles.params import FRIENDS_HEXACOPTER, GRAVITY, resolve_vehicle

P = FRIENDS_HEXACOPTER
HEIGHT_M = 50.0
# noise of the estimate the controller reads and the log keeps (position, velocity, attitude, rates)
NOISY = dict(position_noise_m=0.01, velocity_noise_mps=0.02, attitude_noise_rad=0.003, gyro_noise_rps=0.005)


def with_drag(scale: float):
    af = P.airframe
    return P.model_copy(
        update={"airframe": af.model_copy(update={"drag_coefficient": af.drag_coefficient * scale})}
    )


def star_reference(speed_mps: float, leg_m: float = 30.0, pause_s: float = 2.0):
    """Out-and-back legs from the origin east, north, north-west and north-east at ``speed_mps``.

    Returns ``(reference, duration_s)``; the reference gives position, velocity feed-forward, yaw 0.
    """
    ends = [
        (leg_m, 0.0),
        (0.0, leg_m),
        (-leg_m / math.sqrt(2), leg_m / math.sqrt(2)),
        (leg_m / math.sqrt(2),) * 2,
    ]
    points = [np.zeros(2)]
    for e in ends:
        points += [np.array(e), np.zeros(2)]
    legs, t0 = [], 0.0
    for a, b in itertools.pairwise(points):
        dur = float(np.linalg.norm(b - a)) / speed_mps
        legs.append((t0, dur, a, (b - a) / dur))
        t0 += dur + pause_s

    def reference(t: float) -> tuple[np.ndarray, np.ndarray, float]:
        for start, dur, a, v in legs:
            if t < start:
                return np.r_[a, HEIGHT_M], np.zeros(3), 0.0
            if t <= start + dur:
                return np.r_[a + v * (t - start), HEIGHT_M], np.r_[v, 0.0], 0.0
        return np.r_[points[-1], HEIGHT_M], np.zeros(3), 0.0

    return reference, t0


def fly(
    folder: Path, rng: np.random.Generator, drag_scale: float, speed_mps: float | None
) -> tuple[float, np.ndarray]:
    """Fly the simulator (true drag ``drag_scale`` x the preset's, the autopilot tuned for the
    preset) in a steady wind; legs at ``speed_mps`` or a 30 s hover (None). Writes the folder.

    Returns the true drag coefficient [s/m] and the wind [m/s].
    """
    plant = with_drag(drag_scale)
    heading = rng.uniform(0.0, 2 * math.pi)
    wind = np.array([math.cos(heading), math.sin(heading), 0.0]) * rng.uniform(1.5, 3.0)
    cfg = SimulationConfig(seed=int(rng.integers(2**31)), **NOISY)
    start = hover_state(multirotor_state(P.airframe.rotor_count), np.array([0.0, 0.0, HEIGHT_M]), 0.0, P)
    sim = Simulator(P, None, Wind(wind), cfg, start_state=start, plant_params=plant)
    if speed_mps is None:
        phase = Offboard(PositionOffboard(P, (0.0, 0.0, HEIGHT_M)), duration_s=30.0)
    else:
        reference, duration = star_reference(speed_mps)
        phase = Offboard(PositionOffboard(P, reference), duration_s=duration)
    sim.run_phase("legs", phase)
    log: FlightLog = sim.finish()
    log.write(folder)
    return plant.airframe.drag_coefficient, wind


# --------------------------------------------------------------------------- #
# recovery from the simulator's own flight log
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize(("scale", "seed"), [(3.0, 2401), (1.0 / 3.0, 2402)])
def test_identify_recovers_simulated_drag_within_20_percent(tmp_path, scale, seed):
    rng = np.random.default_rng(seed)
    truth, wind = fly(tmp_path / "flight", rng, scale, speed_mps=5.0)
    assert abs(truth - P.airframe.drag_coefficient) > 0.5 * P.airframe.drag_coefficient  # far from the preset
    out = tmp_path / "id.yaml"
    result = run_identify(tmp_path / "flight", out, plot=False)
    drag = result.drag
    assert drag is not None and drag.accepted, drag
    assert abs(drag.drag_coefficient - truth) < 0.2 * truth
    lo, hi = drag.ci95
    assert lo < drag.drag_coefficient < hi and math.isfinite(drag.std) and drag.std > 0
    assert np.linalg.norm(drag.wind_mps[:2] - wind[:2]) < 0.5  # the steady wind, fitted with c_d
    assert drag.force_from == "differentiated velocity" and drag.thrust_from == "thrust_cmd"
    # the vehicle file carries it, and a mission's vehicle gets it
    stored = yaml.safe_load(out.read_text())
    assert stored["airframe"] == {"drag_coefficient": pytest.approx(drag.drag_coefficient, abs=1e-5)}
    assert resolve_vehicle({"file": str(out)}).airframe.drag_coefficient == pytest.approx(
        drag.drag_coefficient, abs=1e-5
    )
    report = json.loads((tmp_path / "id_fit.json").read_text())
    assert report["drag"]["accepted"] is True
    assert report["drag"]["drag_coefficient"] == pytest.approx(drag.drag_coefficient, abs=1e-6)


# --------------------------------------------------------------------------- #
# refusals
# --------------------------------------------------------------------------- #
def test_hover_log_is_refused_with_the_excitation_message(tmp_path):
    rng = np.random.default_rng(2404)
    fly(tmp_path / "hover", rng, 3.0, speed_mps=None)
    _, data = read_flight_folder(tmp_path / "hover")
    fit = sysid.fit_drag(data)
    assert not fit.accepted
    assert fit.reason.startswith("the log cannot excite the drag: horizontal air-relative speed std")
    assert fit.speed_std_mps < sysid.DragOptions().min_speed_std_mps
    assert math.isnan(fit.drag_coefficient)  # nothing fitted, nothing to write
    assert "drag   not estimated: the log cannot excite the drag" in fit.summary_line()


def synthetic(
    v: np.ndarray, dt: float = 0.02, cd: float = 0.03, wind: tuple[float, float] = (0.0, 0.0)
) -> sysid.DragData:
    """Level flight at yaw 0 with the model's body-plane force exactly, in a steady ``wind`` [m/s]."""
    n = len(v)
    thrust = np.full(n, GRAVITY)
    air = v[:, :2] - np.asarray(wind)
    force = np.column_stack([-cd * thrust * air[:, 0], -cd * thrust * air[:, 1], thrust])
    return sysid.DragData(
        t=dt * np.arange(n),
        eta=np.zeros((n, 3)),
        v=v,
        specific_force=force,
        thrust=thrust,
        airborne=np.ones(n, dtype=bool),
        source="synthetic",
        force_from="model",
        thrust_from="model",
    )


def test_steady_wind_fitted_jointly_and_bias_without_it():
    """A steady wind the estimate does not know biases c_d when the mean velocity is not zero;
    fitted with c_d, it comes out exactly (the docs' warning and its remedy)."""
    t = 0.02 * np.arange(3000)
    v = np.column_stack([3.0 + 2.0 * np.sin(0.3 * t), 1.0 + 2.0 * np.cos(0.2 * t), np.zeros_like(t)])
    data = synthetic(v, cd=0.04, wind=(2.0, -1.0))
    joint = sysid.fit_drag(data)
    assert joint.accepted and joint.drag_coefficient == pytest.approx(0.04, rel=1e-6)
    assert joint.wind_mps == pytest.approx([2.0, -1.0, 0.0], abs=1e-4)
    still = sysid.fit_drag(data, options=sysid.DragOptions(fit_wind=False))
    assert abs(still.drag_coefficient - 0.04) > 0.2 * 0.04  # biased by the unknown wind
    told = sysid.fit_drag(data, options=sysid.DragOptions(fit_wind=False, wind_mps=(2.0, -1.0, 0.0)))
    assert told.drag_coefficient == pytest.approx(0.04, rel=1e-6)


def test_ill_conditioned_regressor_is_refused():
    """Fast flight one way with little speed change: the drag cannot be told from a wind."""
    t = 0.02 * np.arange(3000)
    v = np.column_stack([20.0 + 1.0 * np.sin(0.5 * t), np.zeros_like(t), np.zeros_like(t)])
    fit = sysid.fit_drag(synthetic(v))
    assert not fit.accepted
    assert fit.reason.startswith("the log cannot excite the drag: regressor ill-conditioned")
    assert fit.condition > sysid.DragOptions().max_condition
    # the same regressor with the wind taken as known (zero, here the truth) is fine
    known = sysid.fit_drag(synthetic(v), options=sysid.DragOptions(fit_wind=False))
    assert known.accepted and known.drag_coefficient == pytest.approx(0.03, rel=1e-6)


def test_exact_model_data_give_the_coefficient():
    t = 0.02 * np.arange(3000)
    v = np.column_stack([4.0 * np.sin(0.3 * t), 3.0 * np.cos(0.2 * t), np.zeros_like(t)])
    fit = sysid.fit_drag(synthetic(v, cd=0.05))
    assert fit.accepted and fit.drag_coefficient == pytest.approx(0.05, rel=1e-6)
    assert np.allclose(fit.wind_mps, 0.0, atol=1e-6)


def test_window_limits_the_stretch():
    """An explicit window (``identify --window``) keeps the estimate to it: a hover part is refused."""
    t = 0.02 * np.arange(3000)
    moving = t > 30.0
    v = np.column_stack(
        [np.where(moving, 4.0 * np.sin(0.3 * t), 0.0), np.where(moving, 3.0 * np.cos(0.2 * t), 0.0)]
    )
    data = synthetic(np.column_stack([v, np.zeros_like(t)]), cd=0.05)
    hover = sysid.fit_drag(data, window=(1.0, 25.0))
    assert not hover.accepted and "horizontal air-relative speed std 0.00 m/s" in hover.reason
    assert hover.window_s == pytest.approx((1.0, 25.0), abs=0.021)
    flight = sysid.fit_drag(data, window=(31.0, 59.0))
    assert flight.accepted and flight.drag_coefficient == pytest.approx(0.05, rel=1e-6)


def test_too_short_flight_is_refused():
    v = np.column_stack([np.linspace(0, 5, 100), np.zeros(100), np.zeros(100)])  # 2 s
    fit = sysid.fit_drag(synthetic(v))
    assert not fit.accepted and fit.reason.startswith("no airborne stretch of 5 s")


# --------------------------------------------------------------------------- #
# the real PX4 logs
# --------------------------------------------------------------------------- #
def test_real_logs_outcomes(ulog_dir):
    """Each real log's outcome, as the data allow.

    ekf_failure: fast stabilized-mode flight in every direction: an estimate with an interval;
    gps_interference: an offboard hover: refused for excitation; esc_status_log: a short
    airborne part whose interval is too wide: reported, not used (docs/sysid.md, Rotor drag).
    """
    fits = {p.stem: sysid.fit_drag(sysid.read_drag_ulog(p)) for p in sorted(ulog_dir.glob("*.ulg"))}
    ekf = fits["ekf_failure"]
    assert ekf.accepted and 0.005 < ekf.drag_coefficient < 0.1  # Kamel et al.: 0.01-0.05 s/m
    assert ekf.ci95[0] < ekf.drag_coefficient < ekf.ci95[1] and ekf.std < 0.25 * ekf.drag_coefficient
    assert ekf.force_from == "vehicle_acceleration" and ekf.thrust_from == "body-z specific force"
    gps = fits["gps_interference"]
    assert not gps.accepted and gps.reason.startswith(
        "the log cannot excite the drag: horizontal air-relative speed std"
    )
    esc = fits["esc_status_log"]
    assert not esc.accepted and esc.reason.startswith("estimate too uncertain")
    assert math.isfinite(esc.drag_coefficient) and esc.ci95[0] < esc.drag_coefficient < esc.ci95[1]


def test_identify_writes_drag_only_when_accepted(ulog_dir, tmp_path):
    runner = CliRunner()
    res = runner.invoke(
        app,
        ["identify", str(ulog_dir / "gps_interference.ulg"), "--out", str(tmp_path / "g.yaml"), "--no-plot"],
    )
    assert res.exit_code == 0, res.output
    assert "drag_coefficient: the log cannot excite the drag" in res.output
    assert "airframe" not in yaml.safe_load((tmp_path / "g.yaml").read_text())
    assert json.loads((tmp_path / "g_fit.json").read_text())["drag"]["accepted"] is False
    res = runner.invoke(
        app, ["identify", str(ulog_dir / "ekf_failure.ulg"), "--out", str(tmp_path / "e.yaml"), "--no-plot"]
    )
    assert res.exit_code == 0, res.output
    assert "drag   c_d" in res.output
    assert yaml.safe_load((tmp_path / "e.yaml").read_text())["airframe"]["drag_coefficient"] > 0


def test_csv_log_has_no_drag_estimate(tmp_path):
    rng = np.random.default_rng(2405)
    t = 0.02 * np.arange(1500)
    cmd = np.column_stack([np.repeat(rng.uniform(-0.2, 0.2, 30), 50)] * 3)
    path = sysid.write_csv_log(tmp_path / "steps.csv", t, cmd, cmd)
    result = run_identify(path, tmp_path / "c.yaml", plot=False)
    assert result.drag is None
    assert json.loads((tmp_path / "c_fit.json").read_text())["drag"] is None
