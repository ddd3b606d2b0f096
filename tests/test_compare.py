"""``terrainflight compare``: one mission, wind and seed flown by every strategy.

A short mission over synthetic hills in 4 m/s wind with light turbulence: every
strategy completes over the same air, the table's figures are recomputed here from
the flight logs the folder holds, and the plan tracked by the NMPC holds the height
better than QGroundControl's survey at a 3 m tolerance.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from missiondata import hills_mission
from terrainflight.app.cli import app
from terrainflight.config import mission_from_dict
from terrainflight.errors import InputError
from terrainflight.flight.compare import STRATEGY_NAMES, chainage, run_compare, strategy
from terrainflight.sim.log import FlightLog

HILLS = hills_mission("hills-compare", [[-30, -12], [0, 4], [30, 10]], nodes_per_segment=36)

CSV_M = 1e-6
"""flight.csv holds 10 significant digits: positions of a few metres to 1e-9 m, sums of them to this [m]."""
LOG_REL = 1e-6
"""flight.parquet keeps positions in float32 (2**-24 of each): a length summed over a thousand
steps of them agrees with the flight's own float64 figure to about this share of itself."""


@pytest.fixture(scope="module")
def compared(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict, dict[str, FlightLog]]:
    out = tmp_path_factory.mktemp("compare") / "out"
    run_compare(mission_from_dict(HILLS), out)
    doc = json.loads((out / "compare.json").read_text())
    logs = {"nmpc": FlightLog.read(out)}
    for name in STRATEGY_NAMES[1:]:
        logs[name] = FlightLog.read(out / "flights" / name)
    return out, doc, logs


def test_every_strategy_completes_over_the_same_wind(compared) -> None:
    _, doc, logs = compared
    assert [r["strategy"] for r in doc["strategies"]] == list(STRATEGY_NAMES)
    assert all(r["exit_status"] == "complete" for r in doc["strategies"])
    ref = logs["nmpc"]
    assert doc["wind"]["config"]["seed"] == 7 and doc["simulation_seed"] == 11
    for name, log in logs.items():
        # the same air at the same times: the same seeded turbulence table
        _, i, j = np.intersect1d(np.round(ref["t"], 6), np.round(log["t"], 6), return_indices=True)
        assert len(i) > 1000, name
        assert np.std(ref["wind_x"][i]) > 0.05  # turbulent, not just the mean
        for axis in "xyz":
            np.testing.assert_array_equal(ref[f"wind_{axis}"][i], log[f"wind_{axis}"][j], err_msg=name)
        assert log.meta["wind"] == ref.meta["wind"], name


def _window(
    log: FlightLog, after_takeoff: tuple[str, ...], first: np.ndarray, last: np.ndarray
) -> np.ndarray:
    """The survey window, as compare.json states it, written out again."""
    rows = [k for k in range(len(log)) if log.phase[k] in after_takeoff and log["airborne"][k] > 0.5]
    xy = np.column_stack([log["x"], log["y"]])
    end = next((n for n, k in enumerate(rows) if np.hypot(*(xy[k] - last)) <= 1.0), len(rows) - 1)
    starts = [n for n, k in enumerate(rows[: end + 1]) if np.hypot(*(xy[k] - first)) <= 1.0]
    return np.asarray(rows[(starts[-1] if starts else 0) : end + 1])


def test_table_recomputed_from_the_logs(compared) -> None:
    out, doc, logs = compared
    wp = np.asarray(HILLS["waypoints"]["points"], float)
    for row in doc["strategies"]:
        log = logs[row["strategy"]]
        phases = ("handover", "follow", "land") if row["strategy"] == "nmpc" else ("mission", "land")
        w = _window(log, phases, wp[0], wp[-1])
        assert row["window_rows"] == len(w)
        h = log["z"][w] - log["terrain_z"][w]
        assert row["ground_rms_error_m"] == pytest.approx(float(np.sqrt(np.mean((h - 3.0) ** 2))), abs=CSV_M)
        assert row["ground_min_m"] == pytest.approx(float(h.min()), abs=CSV_M)
        assert row["ground_max_m"] == pytest.approx(float(h.max()), abs=CSV_M)
        t = log["t"]
        assert row["window_s"] == pytest.approx(float(t[w[-1]] - t[w[0]]), abs=1e-9)
        below = log["agl"][w[:-1]] < 2.5  # each row counts for its step to the next one
        assert row["below_h_min_s"] == pytest.approx(float(np.sum(np.diff(t[w])[below])), abs=1e-9)
        step = np.hypot(np.diff(log["x"][w]), np.diff(log["y"][w]))
        assert row["distance_m"] == pytest.approx(float(step.sum()), rel=LOG_REL, abs=CSV_M)
        assert row["below_h_min_m"] == pytest.approx(float(step[below].sum()), rel=LOG_REL, abs=CSV_M)
        assert row["clearance_violations"] == int(np.count_nonzero(log["agl"][w] < 0.0))
        assert row["collision"] is bool(np.any(h < 0) or log.exit_status.value == "crashed")
        assert row["flight_s"] == pytest.approx(float(t[-1] - t[0]), abs=1e-9)
        if row["strategy"] != "nmpc":
            items = np.loadtxt(out / "flights" / row["strategy"] / "items.csv", delimiter=",", skiprows=1)
            assert row["waypoints"] == len(items)
    by = {r["strategy"]: r for r in doc["strategies"]}
    assert by["nmpc"]["waypoints"] == len(wp)
    assert by["qgc-1"]["waypoints"] >= by["qgc-3"]["waypoints"] >= by["qgc-10"]["waypoints"] >= len(wp)
    # the claim: the plan tracked by NMPC + EKF holds the height better than QGC's survey at 3 m
    assert by["nmpc"]["ground_rms_error_m"] < by["qgc-3"]["ground_rms_error_m"]


def test_folder_files_and_report_first_section(compared) -> None:
    out, doc, _ = compared
    with (out / "compare.csv").open() as fh:
        rows = list(csv.reader(fh))
    assert rows[0][0] == "strategy" and [r[0] for r in rows[1:]] == list(STRATEGY_NAMES)
    assert (out / "compare_agl.png").stat().st_size > 10_000
    text = (out / "report.html").read_text()
    # the table and the plot first, then the NMPC flight's own report
    assert text.index('id="compare-section"') < text.index('id="verdict"') < text.index("<details")
    assert (
        text.index('id="compare-section"') < text.index('src="compare_agl.png"') < text.index('id="verdict"')
    )
    for r in doc["strategies"]:
        assert f"<td>{r['strategy']}</td>" in text
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".out.")]  # no temporary folder left


def test_bad_input_exits_2_with_one_line_and_writes_nothing(tmp_path: Path) -> None:
    runner = CliRunner()
    mission = tmp_path / "m.yaml"
    mission.write_text(json.dumps(HILLS))
    out = tmp_path / "out"
    res = runner.invoke(app, ["compare", str(mission), "--out", str(out), "--tolerance", "0"])
    assert res.exit_code == 2
    assert len(res.stderr.strip().splitlines()) == 1 and "--tolerance" in res.stderr
    res = runner.invoke(app, ["compare", str(tmp_path / "missing.yaml"), "--out", str(out)])
    assert res.exit_code == 2 and len(res.stderr.strip().splitlines()) == 1
    res = runner.invoke(app, ["compare", "--out", str(out)])
    assert res.exit_code == 2
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["m.yaml"]


def test_strategy_names() -> None:
    assert {strategy(n).name for n in STRATEGY_NAMES} == set(STRATEGY_NAMES)
    with pytest.raises(InputError, match="unknown strategy"):
        strategy("qgc-7")


def test_chainage_follows_a_lawnmower_forward() -> None:
    line = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 10.0], [0.0, 10.0]])
    xy = np.array([[10.0, 4.0], [90.0, 4.0], [101.0, 5.0], [90.0, 6.0], [10.0, 6.0]])
    # near the second line from the start, the first stays assigned until the path has moved on
    np.testing.assert_allclose(chainage(xy, line), [10.0, 90.0, 105.0, 120.0, 200.0])


def test_items_plan_opens_in_qgroundcontrol_format() -> None:
    from terrainflight.flight import demo_mission
    from terrainflight.flight.compare import items_plan
    from terrainflight.flight.mission_flight import ItemMission
    from terrainflight.planning.mission import flight_terrain, mission_waypoints

    mission = demo_mission()
    terrain = flight_terrain(mission)
    wp = mission_waypoints(mission, terrain)
    z = terrain.height(wp[:, 0], wp[:, 1]) + 3.0
    doc = items_plan(ItemMission(np.column_stack([wp, z]), 1.5), terrain, 6)
    assert doc is not None and doc["fileType"] == "Plan"
    items = doc["mission"]["items"]
    assert [it["command"] for it in items] == [22, 178] + [16] * len(wp) + [
        21
    ]  # take-off, speed, waypoints, land
    assert [it["Altitude"] for it in items[2:-1]] == pytest.approx(list(z))  # AMSL
    lonlat = terrain.to_lonlat(wp)
    np.testing.assert_allclose([it["params"][4:6] for it in items[2:-1]], lonlat[:, ::-1], rtol=0, atol=1e-9)
    assert items[1]["params"][1] == 1.5 and doc["mission"]["cruiseSpeed"] == 1.5
    # a synthetic terrain has no georeference: no .plan
    hills = flight_terrain(mission_from_dict(HILLS))
    assert items_plan(ItemMission(np.array([[0.0, 0.0, 3.0]]), 1.0), hills) is None
