"""Campaign files: validation (exit 2, one line naming the field), expansion, planning DEM, uncertainty."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from terrainflight.app.cli import app
from terrainflight.campaign.spec import load_campaign
from terrainflight.campaign.summary import wilson_interval
from terrainflight.config import AltitudeConfig, PlanningDemConfig, mission_from_dict
from terrainflight.errors import InputError
from terrainflight.flight import mismatched_params
from terrainflight.terrain.degrade import auto_uncertainty_m, degrade_grid, raised_altitude
from terrainflight.terrain.surface import Grid

TINY = {
    "terrain": {"synthetic": {"kind": "flat", "size_m": [60, 60], "resolution_m": 2.0}},
    "waypoints": {"crs": "local", "points": [[0, 0], [4, 0]]},
}


def _campaign(tmp_path: Path, **over: object) -> Path:
    doc = {"name": "t", "seed": 5, "samples": 3, "missions": [{"name": "flat", "mission": TINY}]}
    doc.update(over)
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


@pytest.mark.parametrize(
    ("over", "field"),
    [
        ({"factors": {"wind_sped_mps": {"uniform": [0, 8]}}}, "factors.wind_sped_mps: unknown factor"),
        ({"samples": -3}, "samples"),
        ({"factors": {"mass_scale": {"uniform": [1.2, 0.8]}}}, "factors.mass_scale"),
        ({"factors": {"mass_scale": {"normal": [1.0, -0.1]}}}, "factors.mass_scale"),
        ({"factors": {"mass_scale": {"uniform": [0.8, 1.2, 1.5]}}}, "factors.mass_scale.uniform"),
        ({"factors": {"mass_scale": {"uniform": [0.8, 1.2], "grid": [1.0]}}}, "factors.mass_scale"),
        ({"factors": {"turbulence": {"grid": ["light", "stormy"]}}}, "factors.turbulence.grid"),
        ({"missions": [{"file": "missing.yaml"}]}, "missions[0].file: mission file not found"),
        ({"missions": []}, "missions"),
        ({"missions": [{"name": "x", "mission": {**TINY, "altitud": {}}}]}, "missions[0].mission: altitud"),
    ],
)
def test_bad_campaign_file_exits_2_naming_the_field(tmp_path: Path, over: dict, field: str) -> None:
    path = _campaign(tmp_path, **over)
    result = CliRunner().invoke(app, ["campaign", str(path), "--out", str(tmp_path / "out")])
    assert result.exit_code == 2, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1, result.output
    assert field in lines[0] and str(path) in lines[0]
    assert "Traceback" not in result.output
    assert not (tmp_path / "out").exists()  # nothing half-written


def test_expansion_is_deterministic_and_shares_plans(tmp_path: Path) -> None:
    factors = {
        "wind_speed_mps": {"uniform": [0, 8]},
        "wind_direction_deg": {"uniform": [0, 360]},
        "mass_scale": {"normal": [1.0, 0.5]},
        "uncertainty_m": {"grid": [0.0, 1.0]},
    }
    path = _campaign(tmp_path, factors=factors)
    a, b = load_campaign(path).runs(), load_campaign(path).runs()
    assert len(a) == 2 * 3
    assert [(r.run_id, r.seed, r.values) for r in a] == [(r.run_id, r.seed, r.values) for r in b]
    # common random numbers: the grid cells share the draws of each sample, the samples differ
    cells = {
        r.values["uncertainty_m"]: [x for x in a if x.values["uncertainty_m"] == r.values["uncertainty_m"]]
        for r in a
    }
    assert [r.seed for r in cells[0.0]] == [r.seed for r in cells[1.0]]
    assert [r.values["mass_scale"] for r in cells[0.0]] == [r.values["mass_scale"] for r in cells[1.0]]
    assert len({r.seed for r in cells[0.0]}) == 3
    for r in a:
        assert 0 <= r.values["wind_speed_mps"] <= 8
        assert 0.1 <= r.values["mass_scale"] <= 10.0  # normal draws clipped to the factor's domain
        w = r.mission["wind"]["mean_mps"]
        assert math.hypot(w[0], w[1]) == pytest.approx(r.values["wind_speed_mps"])
        assert r.mission["wind"]["seed"] == r.seed and r.mission["simulation"]["seed"] == r.seed + 1
        assert r.mission["simulation"]["mismatch"]["mass_scale"] == r.values["mass_scale"]
    # wind and mass do not change the plan, the uncertainty does: two plans for six runs
    keys = {r.values["uncertainty_m"]: set() for r in a}
    for r in a:
        keys[r.values["uncertainty_m"]].add(r.plan_key)
    assert all(len(k) == 1 for k in keys.values()) and keys[0.0] != keys[1.0]
    # the draws of a run do not depend on the runs before it: more samples keep the first ones
    more = load_campaign(_campaign(tmp_path, factors=factors, samples=4)).runs()
    assert more[0].values == a[0].values and more[0].seed == a[0].seed


def test_wilson_interval_known_values() -> None:
    # 0 of 10: upper bound 0.2775; 5 of 10: 0.2366 .. 0.7634 (z = 1.96)
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=5e-4)
    assert wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=5e-4)
    assert wilson_interval(200, 200)[1] == pytest.approx(1.0) and wilson_interval(200, 200)[0] > 0.98


def test_wilson_interval_encloses_the_observed_rate_at_every_count() -> None:
    # wilson_interval(0, 3) used to give a lower bound of 5.6e-17 above the rate 0: a negative
    # error bar, on which matplotlib raised and the campaign summary crashed
    for n in range(1, 201):
        for k in (0, 1, n // 2, n - 1, n):
            lo, hi = wilson_interval(k, n)
            assert 0.0 <= lo <= k / n <= hi <= 1.0, (k, n, lo, hi)
        assert wilson_interval(0, n)[0] == 0.0 and wilson_interval(n, n)[1] == 1.0


def test_campaign_figures_draw_zero_and_all_collision_cells(tmp_path) -> None:
    from terrainflight.campaign.summary import METRICS, _rate
    from terrainflight.io.campaign_figures import campaign_figures

    rates = {"uncertainty_m": [("0", _rate(0, 3)), ("1", _rate(3, 3)), ("2", _rate(1, 3))]}
    row = {"status": "ok", "success": True, "collision": False, "window_violation": False}
    row.update(dict.fromkeys(METRICS, 1.0))
    figs = campaign_figures(
        [row], [], tmp_path, metrics=METRICS, factor_prefix="f_", numeric=set(), collision_rates=rates
    )
    assert figs[-1][0] == "Collision rate per uncertainty_m"
    assert (tmp_path / "figures" / "collisions_uncertainty_m.png").stat().st_size > 1000


def test_degraded_planning_grid() -> None:
    x, y = np.arange(0.0, 41.0), np.arange(0.0, 31.0)
    z = 100.0 + 0.2 * x[None, :] + 0.0 * y[:, None]
    g = Grid(x, y, z)
    spec = PlanningDemConfig(bias_m=1.5, shift_m=(2.0, -1.0), slope_deg=2.0, slope_direction_deg=90.0)
    d = degrade_grid(g, spec)
    assert np.allclose(d.x, x + 2.0) and np.allclose(d.y, y - 1.0)
    tilt = math.tan(math.radians(2.0)) * d.y[:, None]
    assert np.allclose(d.z, z + 1.5 + tilt)
    coarse = degrade_grid(g, PlanningDemConfig(resolution_m=10.0, noise_m=0.5, seed=3))
    assert coarse.resolution == pytest.approx((10.0, 10.0))
    again = degrade_grid(g, PlanningDemConfig(resolution_m=10.0, noise_m=0.5, seed=3))
    assert np.array_equal(coarse.z, again.z)  # the noise is seeded
    plane = 100.0 + 0.2 * coarse.x[None, :]
    assert 0.2 < np.std(coarse.z - plane) < 0.9


def test_uncertainty_raises_the_floor() -> None:
    alt = AltitudeConfig(desired_m=3.0, min_m=2.5, max_m=3.5)
    assert raised_altitude(alt, 0.0) == alt
    up = raised_altitude(alt, 1.0)
    assert (up.min_m, up.desired_m, up.max_m) == (3.5, 3.5, 4.0)
    small = raised_altitude(alt, 0.25)
    assert (small.min_m, small.desired_m, small.max_m) == (2.75, 3.0, 3.5)
    # auto: half a cell of the 95th-percentile slope
    x = np.arange(0.0, 300.0, 30.0)
    g = Grid(x, x, 0.25 * x[None, :] + 0.0 * x[:, None])
    assert auto_uncertainty_m(g) == pytest.approx(0.5 * 30.0 * 0.25)


def test_uncertainty_applied_when_planning() -> None:
    from terrainflight.planning.mission import plan_mission

    plan = plan_mission(mission_from_dict({**TINY, "terrain": {**TINY["terrain"], "uncertainty_m": 1.0}}))
    assert plan.ok
    assert plan.altitude["min_m"] == pytest.approx(3.5)
    assert plan.agl.min_m >= 3.5 - 0.05


def test_mismatch_parameters() -> None:
    m = mission_from_dict(
        {**TINY, "simulation": {"mismatch": {"mass_scale": 1.2, "tau_scale": 1.3, "max_thrust_scale": 0.9}}}
    )
    nominal = m.vehicle_params()
    plant, model = mismatched_params(m)
    assert plant.airframe.mass_kg == pytest.approx(1.2 * nominal.airframe.mass_kg)
    assert plant.max_thrust_mps2 * plant.airframe.mass_kg == pytest.approx(
        0.9 * nominal.max_thrust_mps2 * nominal.airframe.mass_kg
    )
    assert model.mpc_attitude.tau[0] == pytest.approx(nominal.mpc_attitude.tau[0] / 1.3)
    assert model.airframe == nominal.airframe and plant.mpc_attitude == nominal.mpc_attitude
    heavy = mission_from_dict({**TINY, "simulation": {"mismatch": {"mass_scale": 6.0}}})
    with pytest.raises(InputError, match=r"simulation\.mismatch"):
        mismatched_params(heavy)


def test_summary_counts_outcomes_per_cell_and_summarizes_an_older_folder(tmp_path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from terrainflight.campaign.store import BASE_FIELDS, ResultStore, row_for, schema
    from terrainflight.campaign.summary import summary_lines, write_summary

    spec = load_campaign(_campaign(tmp_path, factors={"mass_scale": {"grid": [1.0, 1.1]}}))
    runs = spec.runs()
    sch = schema(spec)
    out = tmp_path / "out"
    store = ResultStore(out, sch)
    new = {"outcome", "fault_time_s", "fault_detected", "time_to_detect_s", "min_height_after_fault_m"}
    new |= {"qp_failures", "ekf_rejections", "ekf_inflations", "ekf_reinits"}
    assert new <= {n for n, _ in BASE_FIELDS}
    old_sch = pa.schema([f for f in sch if f.name not in new])  # a folder of an earlier version
    base = {"status": "ok", "exit_status": "complete", "success": True, "collision": False}
    base |= {"window_violation": False, "min_clearance_m": 2.6, "min_height_above_terrain_m": 3.0}
    later = [("landed", 0, 0.11, 2.9), ("landed", 1, 0.12, 3.1), ("crashed", 2, 0.10, 0.4)]
    for run in runs:
        if run.values["mass_scale"] == 1.0:
            row = row_for(run, base, 1, None, old_sch)
            path = store.parts / f"{run.run_id}.parquet"
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(pa.Table.from_pylist([row], schema=old_sch), path)
        else:
            outcome, reinits, detect, low = later.pop(0)
            res = {**base, "outcome": outcome, "collision": outcome == "crashed", "fault_time_s": 20.0}
            res |= {"fault_detected": True, "time_to_detect_s": detect, "min_height_after_fault_m": low}
            res |= {
                "qp_failures": 0,
                "ekf_rejections": 3 * reinits,
                "ekf_inflations": 0,
                "ekf_reinits": reinits,
            }
            store.write(row_for(run, res, 1, None, sch))
    table = store.table()
    assert table.num_rows == 6 and table.schema == sch
    doc = write_summary(spec, runs, table, out)
    old, cell = doc["outcomes"]["cells"]
    assert old["cell"] == {"mission": "flat", "mass_scale": 1.0}
    assert old["flown"] == old["unknown"] == 3 and old["faulted"] == 0
    assert all(r["n"] == 0 for r in old["outcomes"].values())
    assert cell["cell"]["mass_scale"] == 1.1 and cell["unknown"] == 0
    assert cell["outcomes"]["landed"]["count"] == 2 and cell["outcomes"]["crashed"]["count"] == 1
    assert cell["outcomes"]["continued"]["count"] == 0
    assert cell["outcomes"]["landed"]["ci95"] == list(wilson_interval(2, 3))
    assert cell["detected"]["count"] == 3 and cell["time_to_detect_s"]["max"] == pytest.approx(0.12)
    assert cell["min_height_after_fault_m"]["min"] == pytest.approx(0.4)
    assert doc["outcomes"]["all"]["outcomes"]["crashed"]["n"] == 3
    reinit = doc["tracker"]["ekf_reinits"]
    assert (reinit["runs_with"]["count"], reinit["runs_with"]["n"], reinit["total"]) == (2, 3, 3)
    lines = "\n".join(summary_lines(doc))
    assert "flat mass_scale=1.10: 3 flown: continued 0/3" in lines and "crashed 1/3" in lines
    assert "3 without an outcome (older folder)" in lines
    assert "EKF re-initializations in 2/3 runs (total 3)" in lines
    page = (out / "report.html").read_text()
    assert "<h2>Outcomes</h2>" in page and "Tracker counters" in page
