"""The report: PNG figures and a report.html whose numbers are those of the JSON files.

By default the page links plotly.min.js and the PNGs beside it; ``--self-contained``
carries them inside the one file.
"""

from __future__ import annotations

import base64
import itertools
import json
import math
import struct
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from plotly.offline import get_plotlyjs
from typer.testing import CliRunner

from resultdata import SHORT_RUN, Folder, make_result_folder
from terrainflight.app.cli import app
from terrainflight.config import load_mission
from terrainflight.data import demo_mission_path
from terrainflight.errors import InputError
from terrainflight.io.report import build_report, flight_figures, plan_figures
from terrainflight.io.report.html import PLOTLY_JS, LinkedAssets

# every folder here is a copy of one real short demo run (plan + fly), made once per session
pytestmark = SHORT_RUN

PLAN_PNGS = {"plan_3d.png", "plan_topdown.png", "plan_agl.png", "plan_limits.png"}
FLIGHT_PNGS = {
    "flight_3d.png",
    "flight_topdown.png",
    "flight_agl.png",
    "flight_tracking.png",
    "flight_mpc.png",
    "flight_force.png",
}


class _Report(HTMLParser):
    """Collects the summary cells (by table), the images' sources, the inline scripts' sizes and
    every other reference to a file (script src, link href)."""

    def __init__(self) -> None:
        super().__init__()
        self.tables: dict[str, dict[str, tuple[str, str]]] = {}
        self.images: list[str] = []
        self.scripts: list[int] = []
        self.script_srcs: list[str] = []
        self.links: list[str] = []
        self._table: str | None = None
        self._cell: tuple[str, str] | None = None
        self._text: list[str] = []
        self._in_script = False

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        if tag == "table":
            self._table = a.get("id") or ""
            self.tables[self._table] = {}
        elif tag == "td" and "data-key" in a:
            self._cell = (a["data-key"] or "", a.get("data-value") or "")
            self._text = []
        elif tag == "img":
            self.images.append(a.get("src") or "")
        elif tag == "script":
            self._in_script = True
            self.scripts.append(0)
            if "src" in a:
                self.script_srcs.append(a["src"] or "")
        elif tag == "link":
            self.links.append(a.get("href") or "")

    def handle_endtag(self, tag: str) -> None:
        if tag == "td" and self._cell is not None and self._table is not None:
            key, raw = self._cell
            self.tables[self._table][key] = (raw, "".join(self._text))
            self._cell = None
        elif tag == "table":
            self._table = None
        elif tag == "script":
            self._in_script = False

    def handle_data(self, data: str) -> None:
        if self._cell is not None:
            self._text.append(data)
        if self._in_script:
            self.scripts[-1] += len(data)


def _parse(path: Path) -> _Report:
    p = _Report()
    p.feed(path.read_text(encoding="utf-8"))
    return p


def _numeric_leaves(d: dict[str, Any], prefix: str = "") -> dict[str, float]:
    """Every number in a summary JSON, by dotted key (computed here, independently of report.py)."""
    out: dict[str, float] = {}
    for k, v in d.items():
        if not prefix and k in ("mission", "state_layout", "input_layout", "waypoints_local_m"):
            continue
        if isinstance(v, dict):
            out.update(_numeric_leaves(v, f"{prefix}{k}."))
        elif isinstance(v, int | float) and not isinstance(v, bool):
            out[f"{prefix}{k}"] = float(v)
    return out


def _png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", head[16:24])


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Folder:
    return make_result_folder(tmp_path_factory.mktemp("report"), with_flight=True)


@pytest.fixture(scope="module")
def report(folder: Folder) -> Path:
    return build_report(folder.path)


@pytest.fixture(scope="module")
def self_contained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``terrainflight report --self-contained`` of its own copy of the run (its own report.html)."""
    f = make_result_folder(tmp_path_factory.mktemp("self-contained"), with_flight=True)
    r = CliRunner().invoke(app, ["report", "--self-contained", str(f.path)])
    assert r.exit_code == 0, r.output
    return f.path / "report.html"


def _in_folder(folder: Path, src: str) -> Path:
    """The file a relative reference of a page in ``folder`` names; fails for a URL or a path outside."""
    assert src and ":" not in src and not src.startswith(("/", "\\")), src
    target = (folder / src).resolve()
    assert target.parent == folder.resolve(), src
    return target


def test_report_files_exist(folder: Folder, report: Path) -> None:
    assert report == folder.path / "report.html"
    for name in PLAN_PNGS | FLIGHT_PNGS:
        w, h = _png_size(folder.path / name)
        assert w >= 600 and h >= 300, name
    parsed = _parse(report)
    assert sorted(parsed.images) == sorted(PLAN_PNGS | FLIGHT_PNGS)  # by their names, beside the page


def test_report_summary_equals_json(folder: Folder, report: Path) -> None:
    parsed = _parse(report)
    for table, name in (("flight-summary", "flight.json"), ("plan-summary", "plan.json")):
        data = json.loads((folder.path / name).read_text())
        cells = parsed.tables[table]
        leaves = _numeric_leaves(data)
        assert leaves, name
        for key, value in leaves.items():
            raw, shown = cells[key]
            assert float(raw) == value, (name, key)  # exact figure in data-value
            assert math.isclose(float(shown), value, rel_tol=5e-4, abs_tol=1e-12), (name, key, shown)
    flight = json.loads((folder.path / "flight.json").read_text())
    assert parsed.tables["flight-summary"]["exit_status"][1] == flight["exit_status"]
    assert "follow" in parsed.tables["flight-summary"]["phases"][1]


def test_default_report_is_small_and_refers_only_to_files_beside_it(report: Path) -> None:
    text = report.read_text(encoding="utf-8")
    parsed = _parse(report)
    folder = report.parent
    # every figure and plotly.js are files in the folder, none missing or empty
    assert parsed.script_srcs == [PLOTLY_JS] and not parsed.links
    for src in parsed.images + parsed.script_srcs:
        target = _in_folder(folder, src)
        assert target.is_file() and target.stat().st_size > 0, src
    assert (folder / PLOTLY_JS).read_text(encoding="utf-8") == get_plotlyjs()
    # nothing of plotly.js or the PNGs inside: the page is the view's data, the tables and the text
    assert "data:" not in text
    assert max(parsed.scripts) < 500_000
    assert report.stat().st_size < 1_000_000
    assert 'id="view3d"' in text and "Scatter3d".lower() in text.lower()
    assert f"works offline from its folder (plotly.js is {PLOTLY_JS} beside this file)" in text
    assert "inside this file" not in text
    # the mission settings are shown
    assert "desired_m: 3.0" in text and "sagehen-demo" in text


def test_self_contained_report_refers_to_no_file(self_contained: Path) -> None:
    text = self_contained.read_text(encoding="utf-8")
    parsed = _parse(self_contained)
    folder = self_contained.parent
    # plotly.js inlined (several MB), no script, stylesheet or image fetched from elsewhere
    assert max(parsed.scripts) > 1_000_000
    assert not parsed.script_srcs and not parsed.links and "<script src=" not in text
    assert len(parsed.images) == len(PLAN_PNGS | FLIGHT_PNGS)
    prefix = "data:image/png;base64,"
    pngs = {(folder / n).read_bytes() for n in PLAN_PNGS | FLIGHT_PNGS}
    assert all(
        src.startswith(prefix) and base64.b64decode(src[len(prefix) :]) in pngs for src in parsed.images
    )
    assert self_contained.stat().st_size > 4_000_000
    assert not (folder / PLOTLY_JS).exists()  # nothing written beside it that it would need
    assert "works offline (plotly.js is inside this file)" in text and "beside this file" not in text
    assert 'id="view3d"' in text and "desired_m: 3.0" in text


def test_plotly_js_beside_the_report_is_rewritten_only_when_it_differs(tmp_path: Path) -> None:
    target = tmp_path / PLOTLY_JS
    target.write_text("stale plotly.js of an older plotly")
    LinkedAssets(tmp_path).prepare()
    assert target.read_text(encoding="utf-8") == get_plotlyjs()
    stamp = target.stat().st_mtime_ns
    LinkedAssets(tmp_path).prepare()
    assert target.stat().st_mtime_ns == stamp
    assert [p.name for p in tmp_path.iterdir()] == [PLOTLY_JS]  # no temporary file left


def test_plan_only_folder(tmp_path: Path) -> None:
    f = make_result_folder(tmp_path / "p", with_flight=False)
    assert {p.name for p in plan_figures(f.path)} == PLAN_PNGS
    assert flight_figures(f.path) == []
    parsed = _parse(build_report(f.path))
    assert "plan-summary" in parsed.tables and "flight-summary" not in parsed.tables
    assert not any((f.path / n).exists() for n in FLIGHT_PNGS)


def test_cli_report(folder: Folder, tmp_path: Path) -> None:
    r = CliRunner().invoke(app, ["report", str(folder.path)])
    assert r.exit_code == 0 and "report.html" in r.output
    r = CliRunner().invoke(app, ["report", str(tmp_path)])
    assert r.exit_code == 2 and "no results here" in r.output
    assert len(r.output.strip().splitlines()) == 1 and "Traceback" not in r.output
    r = CliRunner().invoke(app, ["report", str(tmp_path / "nope")])
    assert r.exit_code == 2 and "folder not found" in r.output


def test_self_contained_flag_reaches_every_command_that_writes_a_report(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """fly, demo and compare hand ``--self-contained`` to the run (stopped there: nothing is flown)."""
    import terrainflight.flight
    import terrainflight.flight.compare

    seen: list[tuple[str, object]] = []

    def stop(name: str) -> Any:
        def run(*args: Any, **kwargs: Any) -> Any:
            seen.append((name, kwargs.get("self_contained")))
            raise InputError("stopped by the test")

        return run

    monkeypatch.setattr(terrainflight.flight, "run_fly", stop("fly"))
    monkeypatch.setattr(terrainflight.flight, "run_demo", stop("demo"))
    monkeypatch.setattr(terrainflight.flight.compare, "run_compare", stop("compare"))
    out = str(tmp_path / "out")
    mission = str(demo_mission_path())
    for args in (["fly", mission, "--out", out], ["demo", "--out", out], ["compare", "--demo", "--out", out]):
        for flag in ([], ["--self-contained"]):
            r = CliRunner().invoke(app, [*args, *flag, "--quiet"])
            assert r.exit_code == 2 and "stopped by the test" in r.output, r.output
    assert seen == [(n, v) for n in ("fly", "demo", "compare") for v in (False, True)]


def test_half_written_flight_is_bad_input(folder: Folder, tmp_path: Path) -> None:
    for name in ("plan.json", "trajectory.csv", "flight.json"):
        (tmp_path / name).write_bytes((folder.path / name).read_bytes())
    with pytest.raises(InputError, match=r"flight\.csv not found"):
        build_report(tmp_path)


def test_bundled_demo_mission_is_valid_and_small() -> None:
    m = load_mission(demo_mission_path())
    dem = m.dem_path()
    assert dem is not None and dem.is_file() and dem.stat().st_size <= 1_000_000
    assert m.waypoints.crs == "EPSG:4326" and 3 <= len(m.waypoints.points) <= 4
    assert (m.altitude.desired_m, m.altitude.min_m, m.altitude.max_m) == (3.0, 2.5, 3.5)
    assert m.wind.mean_mps == (4.0, 0.0, 0.0) and m.wind.turbulence == "light"
    # the waypoints lie inside the DEM crop, 100..200 m apart, and the licence note is there
    import rasterio
    from pyproj import Transformer

    with rasterio.open(dem) as ds:
        b, crs = ds.bounds, ds.crs
        assert crs.to_epsg() == 26911
    t = Transformer.from_crs("EPSG:4326", crs, always_xy=True)
    pts = [t.transform(lon, lat) for lon, lat in m.waypoints.points]
    for x, y in pts:
        assert b.left + 60 < x < b.right - 60 and b.bottom + 60 < y < b.top - 60
    for (x0, y0), (x1, y1) in itertools.pairwise(pts):
        assert 100 <= math.hypot(x1 - x0, y1 - y0) <= 200
    readme = (dem.parent / "README.md").read_text()
    assert "U.S. Geological Survey" in readme and "public domain" in readme


def test_synthetic_plan_without_crs_or_terrain_grid(tmp_path: Path) -> None:
    """A plan on a synthetic terrain (crs null) and without terrain.npz still gets its report."""
    src = make_result_folder(tmp_path / "src", with_flight=True)
    dst = tmp_path / "synthetic"
    dst.mkdir()
    plan = json.loads((src.path / "plan.json").read_text())
    plan["crs"], plan["origin"] = None, {"x": 0.0, "y": 0.0, "lon": None, "lat": None}
    (dst / "plan.json").write_text(json.dumps(plan))
    for name in ("trajectory.csv", "flight.json", "flight.parquet"):
        (dst / name).write_bytes((src.path / name).read_bytes())
    parsed = _parse(build_report(dst))
    assert parsed.tables["plan-summary"]["crs"][1] == "\u2013"
    assert len(parsed.images) == len(PLAN_PNGS | FLIGHT_PNGS)


def test_plan_height_above_clearance_matches_plan_json(folder: Folder) -> None:
    """The report's height above the clearance surface (from terrain.npz) reproduces plan.json's figures."""
    from terrainflight.io.results import load_results

    res = load_results(folder.path)
    tr = res.trajectory
    assert res.terrain is not None
    # nodes 1..M: node 0 is the fixed start, which plan.json's figures leave out (it hovers at the
    # height the cost pulls to, which above the clearance surface may exceed every later node's)
    agl = (tr["z"] - res.terrain.clearance(tr["x"], tr["y"]))[1:]
    assert abs(agl.min() - res.plan["agl"]["min_m"]) < 1e-6
    assert abs(agl.max() - res.plan["agl"]["max_m"]) < 1e-6
    ground = (tr["z"] - res.terrain.height(tr["x"], tr["y"]))[1:]
    assert abs(ground.min() - res.plan["agl"]["ground_min_m"]) < 1e-6
    assert abs(ground.max() - res.plan["agl"]["ground_max_m"]) < 1e-6
    assert abs(res.terrain.height(tr["x"], tr["y"]) - tr["terrain_z"]).max() < 1e-6


# --------------------------------------------------------------------------- #
# the first screen: verdict, headline figures, 3-D view and height plot
# --------------------------------------------------------------------------- #
def _leaf(data: dict[str, Any], key: str) -> Any:
    for part in key.split("."):
        data = data[part]
    return data


def test_headline_figures_come_first_and_equal_flight_json(folder: Folder, report: Path) -> None:
    text = report.read_text(encoding="utf-8")
    flight = json.loads((folder.path / "flight.json").read_text())
    cells = _parse(report).tables["headline"]
    assert list(cells) == [
        "tracking.rms_m",
        "tracking.max_m",
        "agl.min_above_terrain_m",
        "agl.min_m",
        "landing_error_m",
        "sim.sim_time_s",
        "mpc.solve_time_ms.p99",
    ]
    for key, (raw, _) in cells.items():
        assert float(raw) == _leaf(flight, key), key
    # order in the file: verdict, headline, 3-D view and the height plot, then the folded tables
    pos = [
        text.index(s)
        for s in ('id="verdict"', 'id="headline"', 'id="view3d"', "Height above terrain in flight")
    ]
    assert pos == sorted(pos)
    assert pos[-1] < text.index('<details id="summary-tables"') < text.index('id="flight-summary"')
    assert "completed inside the height window" in text


# --------------------------------------------------------------------------- #
# the report in a real browser (headless Chromium, driven by playwright)
# --------------------------------------------------------------------------- #
CHROMIUM = Path("/usr/bin/chromium")


def _chromium() -> Path:
    """Debian's chromium; .ci/run installs it, so in CI its absence is a failure, not a skip."""
    import os

    if not CHROMIUM.is_file():
        if os.environ.get("CI"):
            pytest.fail(f"{CHROMIUM} missing: .ci/run should have installed Debian's chromium")
        pytest.skip(f"{CHROMIUM} not installed (apt-get install chromium)")
    return CHROMIUM


def test_report_in_headless_chromium(folder: Folder, report: Path) -> None:
    """Opened in Chromium: it renders, the 3-D view draws, no console error, the figures of the
    first screen are flight.json's and lie above the fold of a 1280x800 window."""
    import base64
    import io

    import matplotlib.image as mpimg
    from playwright.sync_api import sync_playwright

    exe = _chromium()
    flight = json.loads((folder.path / "flight.json").read_text())
    problems: list[str] = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(
            executable_path=str(exe),
            # software WebGL: there is no GPU in CI
            args=["--no-sandbox", "--enable-unsafe-swiftshader", "--use-angle=swiftshader"],
        )
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.on("console", lambda m: problems.append(f"console {m.text}") if m.type == "error" else None)
            page.on("pageerror", lambda e: problems.append(f"page error {e}"))
            page.on("requestfailed", lambda r: problems.append(f"request failed {r.url}"))
            loaded: list[str] = []
            page.on("requestfinished", lambda r: loaded.append(r.url.rsplit("/", 1)[-1]))
            page.goto(report.as_uri(), wait_until="load", timeout=240_000)
            page.wait_for_selector("#view3d .gl-container canvas", timeout=120_000)
            # plotly, loaded from plotly.min.js beside the page, drew its SVG layers and WebGL scene
            svg = page.eval_on_selector_all("#view3d svg.main-svg", "ss => ss.length")
            plotted = page.evaluate(
                "() => typeof Plotly === 'object' && !!document.getElementById('view3d')._fullLayout"
            )
            assert page.title() == f"terrainflight report: {folder.mission.name}"
            cells = page.eval_on_selector_all(
                "#headline td",
                "tds => tds.map(td => [td.dataset.key, td.dataset.value, td.dataset.factor, td.innerText,"
                " td.getBoundingClientRect().bottom])",
            )
            canvas = page.eval_on_selector_all(
                "#view3d canvas", "cs => cs.map(c => [c.width, c.height, c.getBoundingClientRect().top])"
            )
            agl_top = page.eval_on_selector(
                'img[alt^="Height above terrain in flight"]', "i => i.getBoundingClientRect().top"
            )
            verdict = page.inner_text("#verdict")
            folded = page.eval_on_selector("#summary-tables", "d => d.open")
            png = page.evaluate(
                "async () => await Plotly.toImage(document.getElementById('view3d'),"
                " {format: 'png', width: 480, height: 360})"
            )
        finally:
            browser.close()
    assert not problems, problems
    assert PLOTLY_JS in loaded and set(PLAN_PNGS | FLIGHT_PNGS) <= set(loaded), loaded
    assert svg >= 1 and plotted
    assert "complete" in verdict and "optimal" in verdict
    assert len(cells) == 7
    for key, raw, factor, shown, bottom in cells:
        value = _leaf(flight, key)
        assert float(raw) == value, key
        assert float(shown) == pytest.approx(value * float(factor), rel=5e-3), key  # 3 significant digits
        assert bottom < 800, key  # on the first screen
    assert canvas and all(w > 300 and h > 200 and top < 800 for w, h, top in canvas), canvas
    assert agl_top < 800
    assert folded is False  # the full tables are below, folded
    # the 3-D scene rendered by WebGL into an image that is not blank: many colours, and the
    # planned path's red among them
    img = mpimg.imread(io.BytesIO(base64.b64decode(png.split(",", 1)[1])), format="png")
    rgb = np.round(img[..., :3] * 255).astype(int).reshape(-1, 3)
    assert len(np.unique(rgb, axis=0)) > 200
    red = (rgb[:, 0] > 170) & (rgb[:, 1] < 90) & (rgb[:, 2] < 90)
    assert red.sum() > 50
