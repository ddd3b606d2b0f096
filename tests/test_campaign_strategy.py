"""The campaign factor ``strategy``: the same seeds per strategy, per-strategy rates in the summary."""

from __future__ import annotations

from pathlib import Path

import yaml

from terrainflight.campaign.runner import run_campaign
from terrainflight.campaign.spec import load_campaign

# a short flight on gentle hills, interpreted (no compile), 200 Hz plant
SHORT = {
    "terrain": {
        "synthetic": {"kind": "hills", "size_m": [120, 120], "resolution_m": 2.0, "height_m": 2.0, "seed": 1}
    },
    "waypoints": {"crs": "local", "points": [[0, 0], [6, 0]]},
    "controller": {"jit": False},
    "simulation": {"plant_rate_hz": 200.0},
}


def test_strategy_factor_common_seeds_and_rates(tmp_path: Path) -> None:
    path = tmp_path / "c.yaml"
    path.write_text(
        yaml.safe_dump(
            {
                "name": "strategies",
                "seed": 5,
                "samples": 2,
                "timeout_s": 300,
                "missions": [{"name": "hills", "mission": SHORT}],
                "factors": {
                    "strategy": {"grid": ["nmpc", "qgc-3"]},
                    "wind_speed_mps": {"uniform": [1, 3]},
                    "turbulence": "light",
                },
            }
        )
    )
    runs = load_campaign(path).runs()
    seeds = {s: [r.seed for r in runs if r.values["strategy"] == s] for s in ("nmpc", "qgc-3")}
    assert seeds["nmpc"] == seeds["qgc-3"] and len(set(seeds["nmpc"])) == 2  # common random numbers
    winds = {s: [r.values["wind_speed_mps"] for r in runs if r.values["strategy"] == s] for s in seeds}
    assert winds["nmpc"] == winds["qgc-3"]
    assert len({r.plan_key for r in runs}) == 1  # one plan for every strategy

    res = run_campaign(path, tmp_path / "out", processes=False, workers=2, progress=False)
    rows = res.table.to_pylist()
    assert [r["status"] for r in rows] == ["ok"] * 4, [r["error"] for r in rows]
    by_strategy = {s: sorted(r["seed"] for r in rows if r["f_strategy"] == s) for s in seeds}
    assert by_strategy["nmpc"] == by_strategy["qgc-3"] == sorted(seeds["nmpc"])
    # the two strategies fly differently on the same seeds
    nmpc = {r["seed"]: r for r in rows if r["f_strategy"] == "nmpc"}
    qgc = {r["seed"]: r for r in rows if r["f_strategy"] == "qgc-3"}
    assert all(nmpc[s]["agl_rms_error_m"] != qgc[s]["agl_rms_error_m"] for s in nmpc)
    assert all(r["agl_rms_error_m"] is not None and r["min_clearance_m"] is not None for r in rows)
    # above the ground below (compare's figure) the plan tracked by the NMPC beats QGC's items
    assert all(nmpc[s]["ground_rms_error_m"] < qgc[s]["ground_rms_error_m"] for s in nmpc)

    st = res.summary["strategies"]
    assert st["common_seeds"] is True
    for s in seeds:
        e = st["by_value"][s]
        assert e["runs"] == 2
        group = [r for r in rows if r["f_strategy"] == s]
        for key, col in (("collisions", "collision"), ("window_violations", "window_violation")):
            assert e[key]["count"] == sum(bool(r[col]) for r in group) and e[key]["n"] == 2
            lo, hi = e[key]["ci95"]
            assert 0.0 <= lo <= e[key]["rate"] <= hi <= 1.0 and hi - lo > 0.3  # Wilson, two runs
        ground = sorted(r["ground_rms_error_m"] for r in group)
        assert e["ground_rms_error_m"]["n"] == 2 and e["ground_rms_error_m"]["min"] == ground[0]
    assert set(res.summary["factors"]["strategy"]["by_value"]) == set(seeds)
    assert "By strategy" in (tmp_path / "out" / "report.html").read_text()
