"""A result folder written by an earlier version still loads, reports, exports and flies."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from terrainflight.app.cli import app
from terrainflight.flight import demo_mission_file
from terrainflight.io.plan_files import plan_summary, read_plan
from terrainflight.io.results import load_results

LEGACY = Path(__file__).resolve().parent / "data" / "legacy_result"


@pytest.fixture
def folder(tmp_path: Path) -> Path:
    out = tmp_path / "legacy"
    shutil.copytree(LEGACY, out)
    return out


def test_an_older_result_folder_loads_with_its_figures(folder: Path) -> None:
    res = load_results(folder)
    flight = json.loads((folder / "flight.json").read_text())
    assert res.flight["exit_status"] == "complete" == flight["exit_status"]
    assert res.flight["tracking"]["max_m"] == flight["tracking"]["max_m"]
    plan = read_plan(folder)
    assert plan.ok and plan.waypoints.shape[0] == 2
    # the reloaded plan samples the stored trajectory at its nodes
    x0, _ = plan.sample(0.0)
    assert abs(x0[0] - res.trajectory["x"][0]) < 1e-6


def test_an_older_plan_json_reads_into_typed_summaries_and_writes_back_the_same(folder: Path) -> None:
    stored = json.loads((folder / "plan.json").read_text())
    plan = read_plan(folder)
    # typed: the figures as fields, what the older file lacks at its default
    assert plan.solver.name == "ipopt" and plan.solver.iterations == stored["solver"]["iterations"]
    assert plan.solver.relaxed_h_plus is None and plan.solver.extra == {}
    assert plan.agl.dense_min_m == stored["agl"]["dense_min_m"] and plan.agl.raw_min_m is None
    assert plan.cost.total == stored["cost"]["total"]
    assert plan.soft_max_height is None and plan.diagnosis is None
    # written back, every section keeps its keys and values
    again = json.loads(json.dumps(plan_summary(plan)))
    for key in ("solver", "agl", "cost", "soft_max_height", "diagnosis"):
        assert again[key] == stored[key], key


def test_a_solver_key_no_field_names_is_kept(folder: Path, tmp_path: Path) -> None:
    data = json.loads((folder / "plan.json").read_text())
    data["solver"]["from_a_newer_planner"] = {"rows": 3}
    shutil.copy(folder / "trajectory.csv", tmp_path / "trajectory.csv")
    (tmp_path / "plan.json").write_text(json.dumps(data))
    plan = read_plan(tmp_path)
    assert plan.solver.extra == {"from_a_newer_planner": {"rows": 3}}
    assert plan_summary(plan)["solver"]["from_a_newer_planner"] == {"rows": 3}
    assert plan.solver.updated(iterations=4, later=1).extra == {
        "from_a_newer_planner": {"rows": 3},
        "later": 1,
    }


def test_an_older_result_folder_reports_and_exports(folder: Path) -> None:
    runner = CliRunner()
    r = runner.invoke(app, ["report", str(folder)])
    assert r.exit_code == 0, r.output
    html = (folder / "report.html").read_text()
    assert "sagehen-demo" in html and "tracking" in html
    for fmt, suffix in (("qgc", ".plan"), ("wpl", ".waypoints"), ("kml", ".kml"), ("geojson", ".geojson")):
        out = folder / f"export{suffix}"
        r = runner.invoke(app, ["export", str(folder), "--format", fmt, "--out", str(out)])
        assert r.exit_code == 0, r.output
        assert out.stat().st_size > 200
    doc = json.loads((folder / "export.plan").read_text())
    assert doc["fileType"] == "Plan" and len(doc["mission"]["items"]) >= 3


def test_an_older_plan_flies_again_with_todays_code(folder: Path, tmp_path: Path) -> None:
    # the mission the plan was made for, as plan.json stores it, over the DEM bundled today
    mission = json.loads((folder / "plan.json").read_text())["mission"]
    mission.pop("source", None)
    with demo_mission_file() as demo:
        mission["terrain"]["dem"] = str(demo.parent / mission["terrain"]["dem"])
        (tmp_path / "mission.yaml").write_text(yaml.safe_dump(mission))
        args = ["fly", str(tmp_path / "mission.yaml"), "--plan", str(folder / "plan.json")]
        r = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "again"), "--quiet"])
    assert r.exit_code == 0, r.output
    again = json.loads((tmp_path / "again" / "flight.json").read_text())
    before = json.loads((folder / "flight.json").read_text())
    assert again["exit_status"] == "complete"
    # the same plan, wind and seeds: the flight agrees with the stored one to within a few centimetres
    assert abs(again["tracking"]["max_m"] - before["tracking"]["max_m"]) < 0.03
