"""Mission-file validation: good files load, malformed ones fail with exit code 2
and one line naming the faulty field."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from terrainflight.app.cli import app
from terrainflight.config import load_mission
from terrainflight.errors import InputError

GOOD = {
    "name": "unit",
    "terrain": {"synthetic": {"kind": "hills", "size_m": [200, 200], "resolution_m": 2.0}},
    "waypoints": {"crs": "local", "points": [[-50, -50], [0, 10], [50, 40]]},
    "altitude": {"desired_m": 3.0, "min_m": 2.5, "max_m": 3.5},
    "planner": {
        "nodes_per_segment": 40,
        "waypoint_tolerance_m": 0.5,
        "weights": {"terrain": 10, "time": 1, "accel": 1, "yaw": 1},
    },
    "vehicle": "friends-hexacopter",
    "wind": {"mean_mps": [4.0, 0.0, 0.0], "turbulence": "light"},
}


def _write(tmp_path: Path, data: object, name: str = "mission.yaml") -> Path:
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else yaml.safe_dump(data))
    return path


def _with(path: str, value: object) -> dict:
    """GOOD with the dotted ``path`` set to ``value`` (``DELETE`` removes it)."""
    import copy

    data = copy.deepcopy(GOOD)
    *head, last = path.split(".")
    node = data
    for key in head:
        node = node.setdefault(key, {})
    if value == "DELETE":
        node.pop(last, None)
    else:
        node[last] = value
    return data


def test_good_mission_loads(tmp_path):
    m = load_mission(_write(tmp_path, GOOD))
    assert m.planner.nodes_per_segment == 40
    assert m.wind.turbulence == "light"
    assert m.vehicle_params().name == "friends-hexacopter"


def test_dem_path_is_relative_to_mission_file(tmp_path):
    data = _with("terrain", {"dem": "dems/site.tif"})
    sub = tmp_path / "missions"
    sub.mkdir()
    m = load_mission(_write(sub, data))
    assert m.dem_path() == (sub / "dems" / "site.tif").resolve()


def test_vehicle_mapping_overrides_preset(tmp_path):
    m = load_mission(
        _write(tmp_path, _with("vehicle", {"preset": "friends-hexacopter", "airframe": {"mass_kg": 2.4}}))
    )
    assert m.vehicle_params().airframe.mass_kg == 2.4


def test_vehicle_file_is_read_by_the_loader_not_the_validator(tmp_path, monkeypatch):
    import terrainflight.config as config
    from terrainflight.config import Mission
    from terrainflight.vehicles.params import resolve_vehicle

    spec = {"file": "vehicles/quad.yaml", "airframe": {"mass_kg": 2.4}}
    # validation checks the entry's shape only: a file that does not exist is no error yet
    Mission.model_validate({**GOOD, "vehicle": spec})
    (tmp_path / "vehicles").mkdir()
    (tmp_path / "vehicles" / "quad.yaml").write_text(yaml.safe_dump({"preset": "x500-quad"}))
    calls = []
    monkeypatch.setattr(config, "resolve_vehicle", lambda *a: calls.append(a) or resolve_vehicle(*a))
    m = load_mission(_write(tmp_path, _with("vehicle", spec)))
    assert len(calls) == 1  # read once, by the loader
    (tmp_path / "vehicles" / "quad.yaml").unlink()
    assert m.vehicle_params().airframe.mass_kg == 2.4  # and not again
    assert len(calls) == 1
    # overrides that do not apply to the file name the mission, the field and the override
    bad = _with("vehicle", {"file": "q.yaml", "airframe": {"mass_kg": -1}})
    (tmp_path / "q.yaml").write_text(yaml.safe_dump({"preset": "x500-quad"}))
    with pytest.raises(InputError, match=r"mission\.yaml: vehicle: airframe\.mass_kg"):
        load_mission(_write(tmp_path, bad))
    result = CliRunner().invoke(app, ["check", str(tmp_path / "mission.yaml")])
    assert result.exit_code == 2 and "vehicle: airframe.mass_kg" in result.stderr


# (mutation, text that must appear in the message: the field path)
MALFORMED = [
    (_with("colour", "red"), "colour: unknown key"),
    (_with("terrain.dem", "a.tif"), "terrain: give exactly one"),
    (_with("terrain", {}), "terrain: give exactly one"),
    (_with("terrain.synthetic.kind", "volcano"), "terrain.synthetic.kind"),
    (_with("terrain.synthetic.resolution_m", -1), "terrain.synthetic.resolution_m"),
    (_with("terrain.synthetic.size_m", [3, 3]), "terrain.synthetic"),
    (_with("terrain.footprint", {"radius_m": -0.2}), "terrain.footprint.radius_m"),
    (_with("terrain.crop_margin_m", "wide"), "terrain.crop_margin_m"),
    (_with("waypoints.points", [[0, 0]]), "waypoints.points: at least 2 waypoints"),
    (_with("waypoints.points", [[0, 0], [1]]), "waypoints.points[1]"),
    (_with("waypoints.points", [[0, 0], ["a", 2]]), "waypoints.points[1][0]"),
    (_with("waypoints.points", [[0, 0], [0, 0]]), "waypoints.points: waypoints 0 and 1 coincide"),
    (_with("waypoints.crs", "mercator"), "waypoints.crs"),
    (_with("waypoints", "DELETE"), "waypoints: Field required"),
    (_with("altitude.min_m", 4.0), "altitude: min_m (4.0) is above desired_m"),
    (_with("altitude.max_m", 2.0), "altitude: min_m (2.5) is not below max_m"),
    (_with("altitude.desired_m", -3), "altitude.desired_m"),
    (_with("planner.waypoint_tolerance_m", -0.5), "planner.waypoint_tolerance_m"),
    (_with("planner.nodes_per_segment", 1), "planner.nodes_per_segment"),
    (_with("planner.nodes_per_segment", "many"), "planner.nodes_per_segment"),
    (_with("planner.weights.time", -1), "planner.weights.time"),
    (_with("planner.weights.speed", 1), "planner.weights.speed: unknown key"),
    (_with("planner.solver", "snopt"), "planner.solver"),
    (_with("vehicle", "no-such-drone"), "vehicle: unknown vehicle preset"),
    (_with("vehicle", {"airframe": {"mass_kg": -2}}), "vehicle"),
    (_with("vehicle", {"file": "missing.yaml"}), "vehicle: "),
    (_with("vehicle", {"file": 3}), "vehicle: 'file' must be the path"),
    (_with("controller.horizon", 0), "controller.horizon"),
    (_with("controller.qp_solver", "gurobi"), "controller.qp_solver"),
    (_with("wind.mean_mps", [4, 0]), "wind.mean_mps"),
    (_with("wind.turbulence", "stormy"), "wind.turbulence"),
    (_with("simulation.plant_rate_hz", 50), "simulation.plant_rate_hz"),
    ("terrain: [unclosed\n", "not valid YAML"),
    ("", "mission file is empty"),
    ("- just\n- a list\n", "expected a mapping"),
]


@pytest.mark.parametrize("data,needle", MALFORMED, ids=[str(i) for i in range(len(MALFORMED))])
def test_malformed_mission_exit_2_names_field(tmp_path, data, needle):
    path = _write(tmp_path, data)
    with pytest.raises(InputError) as exc:
        load_mission(path)
    assert needle in str(exc.value)
    assert str(path.name) in str(exc.value)
    result = CliRunner().invoke(app, ["check", str(path)])
    assert result.exit_code == 2
    lines = [ln for ln in result.stderr.strip().splitlines() if ln]
    assert len(lines) == 1, result.stderr
    assert needle in lines[0]
    assert "Traceback" not in result.output + result.stderr


def test_missing_mission_file(tmp_path):
    result = CliRunner().invoke(app, ["check", str(tmp_path / "nope.yaml")])
    assert result.exit_code == 2
    assert "nope.yaml: mission file not found" in result.stderr


def test_check_reports_valid_mission(tmp_path):
    result = CliRunner().invoke(app, ["check", str(_write(tmp_path, GOOD))])
    assert result.exit_code == 0, result.output
    assert "valid mission 'unit'" in result.stdout
    assert "3 (local)" in result.stdout


def test_version_and_help():
    from terrainflight import __version__

    result = CliRunner().invoke(app, ["--version"])
    assert result.exit_code == 0 and __version__ in result.stdout
    result = CliRunner().invoke(app, ["--help"])
    assert result.exit_code == 0 and "check" in result.stdout
