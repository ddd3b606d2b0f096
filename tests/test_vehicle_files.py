"""Vehicle files that compose: {file: X, ...overrides}, `identify --base`, and the
message when the held-back part of a log does not excite an axis."""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from terrainflight.app.cli import app
from terrainflight.config import load_mission
from terrainflight.errors import InputError
from terrainflight.sim.experiments import attitude_response, identification_command
from terrainflight.vehicles import sysid
from terrainflight.vehicles.params import PRESETS, X500_QUAD, load_vehicle_file, resolve_vehicle

MISSION = {
    "terrain": {"synthetic": {"kind": "flat", "size_m": [100, 100], "resolution_m": 2.0}},
    "waypoints": {"crs": "local", "points": [[-20, 0], [20, 0]]},
}


def test_vehicle_file_with_overrides_composes(tmp_path):
    base = tmp_path / "vehicles" / "heavy_quad.yaml"
    base.parent.mkdir()
    base.write_text(yaml.safe_dump({"preset": "x500-quad", "name": "heavy", "airframe": {"mass_kg": 2.4}}))
    mission = tmp_path / "m.yaml"
    spec = {
        "file": "vehicles/heavy_quad.yaml",
        "airframe": {"drag_coefficient": 0.02},
        "mpc_limits": {"vxy_max_mps": 1.5},
    }
    mission.write_text(yaml.safe_dump({**MISSION, "vehicle": spec}))
    vp = load_mission(mission).vehicle_params()
    assert vp.airframe.mass_kg == 2.4  # from the file
    assert vp.airframe.drag_coefficient == 0.02  # the mission's override
    assert vp.mpc_limits.vxy_max_mps == 1.5
    assert vp.airframe.rotor_count == 4 and vp.airframe.rotors == X500_QUAD.airframe.rotors  # from the preset
    assert vp.name == "heavy (modified)"
    # the heavier quad has less thrust to spare: its derived cap follows its own airframe
    assert vp.mpc_limits.thrust_max_mps2 == pytest.approx(0.85 * vp.max_thrust_mps2)
    assert vp.hover_thrust_fraction == pytest.approx(2.4 * 9.81 / X500_QUAD.airframe.max_thrust_n)
    # a file including itself is a clear error
    loop = tmp_path / "loop.yaml"
    loop.write_text(yaml.safe_dump({"file": "loop.yaml"}))
    with pytest.raises(InputError, match="loop"):
        load_vehicle_file(loop)
    # a derived cap re-derives when a vehicle built on it gets more thrust
    strong = resolve_vehicle({"preset": "x500-quad", "airframe": {"rotor_speed_max": 1400.0}})
    assert strong.mpc_limits.thrust_max_mps2 == 15.0
    # an explicit cap above what the airframe gives is refused, naming the field
    with pytest.raises(ValueError, match=r"mpc_limits\.thrust_max_mps2 20"):
        resolve_vehicle({"preset": "x500-quad", "mpc_limits": {"thrust_max_mps2": 20.0}})


@pytest.fixture(scope="module")
def x500_log(tmp_path_factory):
    """40 s of attitude steps of the simulated x500 (autopilot + 6-DOF plant) as a CSV log."""
    folder = tmp_path_factory.mktemp("x500")
    resp = attitude_response(X500_QUAD, identification_command(40.0, seed=3), 40.0)
    return resp.write_csv(folder / "x500_steps.csv")


def test_identify_base_round_trip(x500_log, tmp_path):
    """`identify --base PRESET_OR_FILE`: the file stores the base and what was identified; a
    mission flies the base's airframe with the identified attitude models; identifying again
    on top of the identified file gives the same values."""
    runner = CliRunner()
    # a base that is itself a file, in another folder
    custom = tmp_path / "airframes" / "my_x500.yaml"
    custom.parent.mkdir()
    custom.write_text(
        yaml.safe_dump({"preset": "x500-quad", "name": "my x500", "airframe": {"mass_kg": 2.1}})
    )
    out = tmp_path / "identified" / "x500_id.yaml"
    res = runner.invoke(
        app, ["identify", str(x500_log), "--out", str(out), "--base", str(custom), "--no-plot"]
    )
    assert res.exit_code == 0, res.output + res.stderr
    stored = yaml.safe_load(out.read_text())
    assert stored["file"] == "../airframes/my_x500.yaml"  # the base, relative to the identified file
    assert set(stored) == {"file", "name", "mpc_attitude", "planner_attitude"}  # and only what was identified
    assert "base: " in out.read_text()
    vp = load_vehicle_file(out)
    assert vp.airframe.mass_kg == 2.1 and vp.airframe.rotor_count == 4
    assert vp.name.startswith("my x500 (identified from x500_steps.csv)")
    fit = sysid.identify(sysid.load_log(x500_log), base=custom)
    for i, axis in enumerate(sysid.AXES):
        assert vp.mpc_attitude.tau[i] == pytest.approx(fit.axes[axis].first_order.params["tau"], abs=1e-4)
        # the simulated x500 is what the preset was identified from
        assert vp.mpc_attitude.tau[i] == pytest.approx(X500_QUAD.mpc_attitude.tau[i], rel=0.06)
    # a preset base
    out2 = tmp_path / "x500_preset_id.yaml"
    res = runner.invoke(
        app, ["identify", str(x500_log), "--out", str(out2), "--base", "x500-quad", "--no-plot"]
    )
    assert res.exit_code == 0, res.output + res.stderr
    assert yaml.safe_load(out2.read_text())["preset"] == "x500-quad"
    assert load_vehicle_file(out2).airframe == PRESETS["x500-quad"].airframe
    # again on top of the identified file: same attitude models, same airframe
    out3 = tmp_path / "again.yaml"
    res = runner.invoke(app, ["identify", str(x500_log), "--out", str(out3), "--base", str(out), "--no-plot"])
    assert res.exit_code == 0, res.output + res.stderr
    again = load_vehicle_file(out3)
    assert again.airframe == vp.airframe
    np.testing.assert_allclose(again.mpc_attitude.tau, vp.mpc_attitude.tau, atol=1e-4)
    np.testing.assert_allclose(again.planner_attitude.omega, vp.planner_attitude.omega, atol=1e-4)
    # an unknown base is one clear line, exit code 2
    bad = runner.invoke(
        app, ["identify", str(x500_log), "--out", str(tmp_path / "z.yaml"), "--base", "zeppelin"]
    )
    assert bad.exit_code == 2 and "unknown vehicle preset 'zeppelin'" in bad.stderr


def test_unexcited_validation_part_is_reported(tmp_path):
    """Roll moves only in the first 60 % of the window: the held-back 30 % cannot validate
    it, and identify says so instead of reporting a validation VAF near 0."""
    rng = np.random.default_rng(21)
    dt, n = 0.02, 3000  # 60 s
    t = np.arange(n) * dt
    cmd = np.zeros((n, 3))
    k = 0
    while k < n:  # random steps on roll and pitch
        hold = int(rng.uniform(0.4, 1.2) / dt)
        cmd[k : k + hold, 0:2] = rng.uniform(-0.25, 0.25, 2)
        k += hold
    cmd[int(0.6 * n) :, 0] = 0.0  # roll held at zero from 36 s on
    att = np.column_stack([sysid.simulate_first_order(cmd[:, i], 0.0, dt, 0.98, 0.15) for i in range(3)])
    att += 1e-4 * rng.standard_normal(att.shape)
    path = sysid.write_csv_log(tmp_path / "roll_early.csv", t, cmd, att)
    fit = sysid.identify(sysid.load_log(path), (0.0, 60.0))
    roll, pitch = fit.axes["roll"].first_order, fit.axes["pitch"].first_order
    assert roll is not None and math.isnan(roll.vaf_validation)
    assert "not excited" in roll.validation_note and "no validation VAF" in roll.validation_note
    assert pitch is not None and pitch.vaf_validation > 0.99 and pitch.validation_note == ""
    assert fit.validation_notes() == [f"roll: {roll.validation_note}"]
    assert fit.axes["roll"].identified_first  # the fit itself is fine
    res = CliRunner().invoke(
        app, ["identify", str(path), "--out", str(tmp_path / "v.yaml"), "--window", "0:60", "--no-plot"]
    )
    assert res.exit_code == 0, res.output + res.stderr
    assert "note: roll: held-back part (last 30% of the window) not excited" in res.stdout
    assert "val n/a" in res.stdout
    assert "NOT VALIDATED: roll" in (tmp_path / "v.yaml").read_text()
    detail = (tmp_path / "v_fit.json").read_text()
    assert '"validation_note"' in detail and '"vaf_validation": null' in detail
