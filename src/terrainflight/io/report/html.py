"""The ``report.html`` of a result folder.

:func:`build_report` writes the plan's and the flight's figures and the page: the
figures, the summary figures of ``plan.json`` / ``flight.json``, the mission settings
and an interactive plotly 3-D view. The page works offline either way; how it reaches
plotly.js and the PNGs is one of two small strategies (:class:`LinkedAssets`, the
default, and :class:`InlineAssets`):

* linked: plotly.js is written once beside the page as ``plotly.min.js`` and the
  figures, which lie in the folder already, are referenced by their file names, so the
  page stays small whatever the figures weigh and works while it stays in its folder;
* self-contained: plotly.js and the PNGs (base64) are inside the one file, which can be
  mailed or moved alone, at the price of plotly.js's megabytes.
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol
from urllib.parse import quote

import numpy as np
import yaml

from terrainflight._util.files import atomic_write
from terrainflight.errors import InputError
from terrainflight.io.compare_figures import compare_section
from terrainflight.io.report.figures import (
    _MAP_COLOURS,
    FLIGHT_COLOUR,
    PLAN_COLOUR,
    _exaggeration,
    _region,
    _terrain_window,
)
from terrainflight.io.report.flight import _flight_figures
from terrainflight.io.report.plan import _plan_figures
from terrainflight.io.results import Results, load_results

REPORT_HTML = "report.html"
PLOTLY_JS = "plotly.min.js"
"""plotly.js beside a linked report: the name plotly's ``include_plotlyjs="directory"`` refers to."""


LABELS: dict[str, str] = {
    "status": "plan status",
    "solver.name": "NLP solver",
    "solver.iterations": "solver iterations",
    "solver.solve_time_s": "solve time [s]",
    "solver.build_time_s": "build time [s]",
    "total_time_s": "total flight time of the plan [s]",
    "segment_durations_s": "segment durations [s]",
    "nodes_per_segment": "nodes per segment",
    "waypoint_tolerance_m": "waypoint tolerance \u03c3 [m]",
    "waypoint_errors_m": "waypoint errors [m]",
    "agl.min_m": "lowest height above clearance surface [m]",
    "agl.max_m": "highest height above clearance surface [m]",
    "agl.rms_error_m": "RMS of height above clearance surface minus desired [m]",
    "agl.ground_min_m": "lowest height above the ground below [m]",
    "agl.ground_max_m": "highest height above the ground below (bounded by h\u207a) [m]",
    "agl.ground_rms_error_m": "RMS of height above the ground below minus desired [m]",
    "agl.dense_min_m": "lowest height, dense check against the raw DEM [m]",
    "agl.raw_min_m": "lowest height above the raw DEM (bilinear, no spline) [m]",
    "agl.raw_max_m": "highest height above the raw DEM [m]",
    "agl.raw_rms_error_m": "RMS of height above the raw DEM minus desired [m]",
    "agl.raw_departure_max_m": "largest departure of the surface planned on from the raw DEM under the path [m]",
    "cost.total": "cost, total",
    "crs": "CRS of the local frame",
    "exit_status": "exit status",
    "tracking.rms_m": "tracking error RMS [m]",
    "tracking.max_m": "tracking error max [m]",
    "mpc.solve_time_ms.p50": "MPC solve time median [ms]",
    "mpc.solve_time_ms.p99": "MPC solve time 99th percentile [ms]",
    "mpc.solve_time_ms.max": "MPC solve time max [ms]",
    "mpc.failures": "MPC failures",
    "ekf.force_rms_error_n": "EKF external-force RMS error [N]",
    "sim.real_time_factor": "simulation real-time factor [-]",
}
_SKIP = {"mission", "state_layout", "input_layout", "waypoints_local_m"}


def flatten_summary(data: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    """Scalar leaves of a summary JSON as ``(dotted.key, value)``; lists of scalars stay lists."""
    rows: list[tuple[str, Any]] = []
    for k, v in data.items():
        key = f"{prefix}{k}"
        if not prefix and k in _SKIP:
            continue
        if isinstance(v, Mapping):
            rows.extend(flatten_summary(v, key + "."))
        else:
            rows.append((key, v))
    return rows


def _fmt(v: Any, key: str = "") -> str:
    if isinstance(v, bool) or v is None:
        return str(v).lower() if v is not None else "\u2013"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return "nan"
        if key.endswith(("lon", "lat")):
            return f"{v:.7f}"  # degrees: 1e-7 deg is about 1 cm
        return f"{v:.1f}" if abs(v) >= 1e4 else f"{v:.4g}"
    if isinstance(v, list) and not v:
        return "none"
    if isinstance(v, list) and all(isinstance(x, int | float) and not isinstance(x, bool) for x in v):
        if len(v) > 8:
            return f"{len(v)} values, {_fmt(min(v))} to {_fmt(max(v))}"
        return ", ".join(_fmt(x) for x in v)
    if isinstance(v, list) and all(isinstance(x, Mapping) and "name" in x for x in v):
        parts = []
        for x in v:
            if "start" in x and "end" in x:
                parts.append(f"{x['name']} {_fmt(x['start'])}\u2013{_fmt(x['end'])} s")
            else:
                parts.append(str(x["name"]))
        return "; ".join(parts)
    if isinstance(v, str):
        return v
    if isinstance(v, list) and len(v) > 2:
        return f"{len(v)} entries (see the JSON file)"
    text = json.dumps(v)
    return text if len(text) <= 120 else text[:117] + "..."


def _raw(v: Any) -> str:
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return v
    return json.dumps(v)


_UNITS = (("_mps2", "m/s\u00b2"), ("_mps", "m/s"), ("_ms", "ms"), ("_rps", "rad/s"), ("_deg", "deg"),
          ("_hz", "Hz"), ("_m", "m"), ("_s", "s"), ("_n", "N"))  # fmt: skip


def _label(key: str) -> str:
    """Readable label of a summary key: known keys by name, others from the key and its unit suffix."""
    if key in LABELS:
        return LABELS[key]
    parts, unit = [], ""
    for part in key.split("."):
        for suffix, u in _UNITS:
            if part.endswith(suffix) and len(part) > len(suffix):
                part, unit = part[: -len(suffix)], u  # a unit on a parent applies to its leaves
                break
        parts.append(part.replace("_", " "))
    label = " ".join(parts)
    return f"{label} [{unit}]" if unit else label


class _MissionDumper(yaml.SafeDumper):
    """YAML with short lists of numbers on one line (``[4.0, 0.0, 0.0]``)."""


def _represent_list(dumper: yaml.SafeDumper, data: list[Any]) -> yaml.Node:
    flow = all(isinstance(v, int | float | str | bool) or v is None for v in data) and len(data) <= 8
    return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=flow)


_MissionDumper.add_representer(list, _represent_list)


def _table(rows: Sequence[tuple[str, Any]], table_id: str) -> str:
    out = [
        f'<table id="{table_id}"><thead><tr><th>quantity</th><th>value</th><th>key</th></tr></thead><tbody>'
    ]
    for key, v in rows:
        label = _label(key)
        out.append(
            f'<tr><td>{html.escape(label)}</td><td class="v" data-key="{html.escape(key)}" '
            f'data-value="{html.escape(_raw(v))}">{html.escape(_fmt(v, key))}</td>'
            f"<td><code>{html.escape(key)}</code></td></tr>"
        )
    out.append("</tbody></table>")
    return "\n".join(out)


class ReportAssets(Protocol):
    """How the page reaches plotly.js and the figures: the one choice between the report's two modes.

    The page is built by one code path; only these answers differ between a page that
    links the files beside it and one that carries them inside.
    """

    include_plotlyjs: bool | str
    """What plotly's ``Figure.to_html`` is given: ``True`` inlines plotly.js, ``"directory"``
    emits ``<script src="plotly.min.js">``."""
    offline_note: str
    """The caption's words on how the page works offline, true of this mode."""

    def image_src(self, path: Path) -> str:
        """The ``src`` of the ``<img>`` of the PNG ``path`` (a file in the report's folder)."""
        ...

    def prepare(self) -> None:
        """Write what the page refers to beside it (before the page itself is written)."""
        ...


class LinkedAssets:
    """plotly.js as ``plotly.min.js`` beside the page, the figures by their relative file names.

    The figures lie in the result folder already and plotly.js is the same for every
    report, so the page holds only what is its own: it stays small, and works offline
    while it stays in its folder.

    Parameters
    ----------
    folder : Path
        The result folder the page is written into.
    """

    include_plotlyjs: bool | str = "directory"
    offline_note = f"works offline from its folder (plotly.js is {PLOTLY_JS} beside this file)"

    def __init__(self, folder: Path) -> None:
        self.folder = folder

    def image_src(self, path: Path) -> str:
        return quote(path.relative_to(self.folder).as_posix())

    def prepare(self) -> None:
        """Write ``plotly.min.js`` of the installed plotly (atomically; left alone when it is already that)."""
        from plotly.offline import get_plotlyjs

        data = get_plotlyjs().encode("utf-8")
        path = self.folder / PLOTLY_JS
        if not (path.is_file() and path.stat().st_size == len(data) and path.read_bytes() == data):
            atomic_write(path, lambda fh: fh.write(data), binary=True)


class InlineAssets:
    """plotly.js and the figures (base64) inside the page: one self-contained file to mail or move alone."""

    include_plotlyjs: bool | str = True
    offline_note = "works offline (plotly.js is inside this file)"

    def image_src(self, path: Path) -> str:
        return "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode("ascii")

    def prepare(self) -> None:
        """Nothing to write: the page carries everything."""


def report_assets(folder: Path, self_contained: bool = False) -> ReportAssets:
    """The strategy of a report in ``folder``: :class:`InlineAssets` if ``self_contained``, else linked."""
    return InlineAssets() if self_contained else LinkedAssets(folder)


def _img(path: Path, caption: str, assets: ReportAssets) -> str:
    return (
        f'<figure><img alt="{html.escape(caption)}" src="{html.escape(assets.image_src(path))}">'
        f"<figcaption>{html.escape(caption)}</figcaption></figure>"
    )


CAPTIONS = {
    "plan_3d.png": "Planned path over the terrain surface (3-D).",
    "plan_topdown.png": "Top view: hillshade and contours of the DEM, the planned path and the waypoints; "
    "below, a zoom on each waypoint with its tolerance circle.",
    "plan_agl.png": "Top: altitude of the plan over the terrain profile. Bottom: the height above the "
    "ground below, which h\u207a bounds and the desired height refers to, and the height above the "
    "footprint clearance surface, which h\u207b bounds.",
    "plan_limits.png": "Speeds, thrust, attitude and accelerations of the plan against the planner's limits.",
    "flight_3d.png": "Flown path (blue) and plan (red) over the terrain (3-D).",
    "flight_topdown.png": "Top view of the flown path and the plan; zooms on each waypoint.",
    "flight_agl.png": "Height above terrain in flight, flight phases shaded: above the ground below with its bound "
    "h\u207a, above the footprint clearance surface with its bound h\u207b.",
    "flight_tracking.png": "Tracking error against the reference, and the state estimate's position error.",
    "flight_mpc.png": "MPC solve time per control step, against the control period.",
    "flight_force.png": "External force estimated by the EKF against the simulated true force.",
}


#: most points of one path trace in the 3-D view: a long flight's path is drawn through evenly
#: spaced samples (the files keep every row), so the page's size is bounded whatever the flight's length
VIEW_MAX_POINTS = 5000


def view_indices(n: int, max_points: int = VIEW_MAX_POINTS) -> np.ndarray:
    """Indices of at most ``max_points`` evenly spaced samples of ``n``, the first and last included."""
    if n <= max_points:
        return np.arange(n)
    return np.unique(np.round(np.linspace(0, n - 1, max_points)).astype(int))


def _plotly_view(res: Results, include_plotlyjs: bool | str = False) -> str:
    """An interactive 3-D view (terrain surface, plan, flight, waypoints) as an HTML fragment.

    ``include_plotlyjs`` is plotly's: ``False`` gives the view alone (plotly.js loaded
    elsewhere), ``True`` inlines plotly.js, ``"directory"`` refers to ``plotly.min.js``.
    """
    import plotly.graph_objects as go

    traces: list[Any] = []
    win = _terrain_window(res, max_cells=120)
    if win is not None:
        x, y, z = win
        traces.append(
            go.Surface(
                x=x,
                y=y,
                z=z,
                colorscale=[[i / (len(_MAP_COLOURS) - 1), c] for i, c in enumerate(_MAP_COLOURS)],
                opacity=0.9,
                showscale=True,
                name="terrain",
                colorbar={"title": {"text": "elevation [m]"}, "len": 0.6},
            )
        )

    def path(table: Any, name: str, colour: str, width: float) -> Any:
        """A path's line through at most ``VIEW_MAX_POINTS`` of its samples."""
        k = view_indices(len(table["t"]))
        return go.Scatter3d(
            x=table["x"][k],
            y=table["y"][k],
            z=table["z"][k],
            mode="lines",
            name=name,
            line={"color": colour, "width": width},
        )

    tr = res.trajectory
    traces.append(path(tr, "planned path", PLAN_COLOUR, 5))
    if res.flight_log is not None:
        traces.append(path(res.flight_log, "flown path", FLIGHT_COLOUR, 3))
    try:
        wps = res.waypoints_local()
        at = res.waypoint_indices()
        traces.append(
            go.Scatter3d(
                x=wps[:, 0],
                y=wps[:, 1],
                z=tr["z"][at],
                mode="markers+text",
                name="waypoints",
                text=[f"WP{i}" for i in range(len(wps))],
                marker={"size": 5, "color": "black"},
            )
        )
    except InputError:
        pass
    x0, x1, y0, y1 = _region(res)
    zs = np.concatenate([tr["z"], win[2].ravel()]) if win is not None else tr["z"]
    dz = max(float(np.nanmax(zs) - np.nanmin(zs)), 1e-3)
    dmax = max(x1 - x0, y1 - y0)
    exag = _exaggeration(dmax, dz)
    fig = go.Figure(traces)
    fig.update_layout(
        height=460,
        margin={"l": 0, "r": 0, "t": 30, "b": 0},
        title={
            "text": f"terrain, plan and flight (vertical exaggeration \u00d7{exag:.1f})"
            if exag > 1.05
            else ""
        },
        scene={
            "xaxis": {"title": {"text": "east [m]"}},
            "yaxis": {"title": {"text": "north [m]"}},
            "zaxis": {"title": {"text": "elevation [m]"}},
            "aspectmode": "manual",
            "aspectratio": {"x": (x1 - x0) / dmax, "y": (y1 - y0) / dmax, "z": dz * exag / dmax},
        },
        legend={"x": 0.0, "y": 1.0},
    )
    return fig.to_html(
        full_html=False,
        include_plotlyjs=include_plotlyjs,
        div_id="view3d",
        default_width="100%",
        config={"responsive": True, "displaylogo": False},
    )


CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}
h1{font-size:1.6em;margin-bottom:.2em} h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:1.6em}
table{border-collapse:collapse;margin:.5em 0 1em 0;font-size:.92em} th,td{border:1px solid #ddd;padding:.25em .6em;text-align:left}
th{background:#f3f3f3} td.v{font-variant-numeric:tabular-nums;text-align:right} code{color:#666;font-size:.9em}
figure{margin:1em 0} img{max-width:100%;border:1px solid #eee} figcaption{color:#555;font-size:.9em}
.status{display:inline-block;padding:.1em .6em;border-radius:.8em;color:#fff;font-weight:600}
.ok{background:#2ca02c} .bad{background:#d62728} .meh{background:#ff7f0e}
pre{background:#f7f7f7;padding:.8em;overflow:auto;font-size:.85em}
body{max-width:1400px;margin:.8em auto} h1{margin:.1em 0}
.verdict{font-size:1.15em;margin:.3em 0 .5em 0} .verdict .status{font-size:.95em}
table.headline{width:100%;table-layout:fixed;margin:.3em 0 .6em 0} table.headline th{font-weight:500;font-size:.85em;color:#444;background:#fafafa}
table.headline td{font-size:1.45em;font-weight:600;text-align:center;font-variant-numeric:tabular-nums}
.first{display:grid;grid-template-columns:minmax(0,1.05fr) minmax(0,1fr);gap:.8em;align-items:start}
.first figure{margin:0} .first img{width:100%}
.warnings{background:#fff4e5;border:1px solid #ff7f0e;border-radius:.3em;padding:.3em .8em;margin:.3em 0 .6em 0}
.warnings ul{margin:.2em 0}
details{margin:.6em 0;border:1px solid #ddd;border-radius:.3em;padding:.3em .8em} summary{cursor:pointer;font-weight:600;font-size:1.05em}
"""


def _badge(text: str, good: Iterable[str], bad: Iterable[str]) -> str:
    cls = "ok" if text in good else "bad" if text in bad else "meh"
    return f'<span class="status {cls}">{html.escape(text)}</span>'


HEADLINE = (
    # (key in flight.json, label, unit shown, factor from the JSON's unit to the unit shown)
    ("tracking.rms_m", "tracking error RMS", "cm", 100.0),
    ("tracking.max_m", "tracking error max", "cm", 100.0),
    ("agl.min_above_terrain_m", "lowest height above the ground", "m", 1.0),
    ("agl.min_m", "lowest height above the clearance surface", "m", 1.0),
    ("landing_error_m", "landing error", "cm", 100.0),
    ("sim.sim_time_s", "flight time", "s", 1.0),
    ("mpc.solve_time_ms.p99", "MPC solve time p99", "ms", 1.0),
)
"""The figures of the first screen, in this order; each cell carries the exact JSON value."""

PLAN_HEADLINE = (
    ("agl.min_above_terrain_m", "lowest planned height above the ground", "m", 1.0),
    ("agl.min_m", "lowest planned height above the clearance surface", "m", 1.0),
    ("agl.dense_min_m", "lowest height, dense check", "m", 1.0),
    ("total_time_s", "planned flight time", "s", 1.0),
    ("solver.solve_time_s", "solve time", "s", 1.0),
)
"""The first screen's figures for a folder with a plan and no flight (from ``plan.json``)."""


def _leaf(data: Mapping[str, Any], key: str) -> Any:
    node: Any = data
    for part in key.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return None
        node = node[part]
    return node


def _headline(res: Results) -> str:
    """One row of the figures that matter, labelled with their units (exact value in data-value)."""
    data, spec, source = (
        (res.flight, HEADLINE, "flight.json")
        if res.flight is not None
        else (res.plan, PLAN_HEADLINE, "plan.json")
    )
    head, cells = [], []
    for key, label, unit, factor in spec:
        v = _leaf(data, key)
        shown = f"{v * factor:.3g}" if isinstance(v, int | float) and not isinstance(v, bool) else "\u2013"
        head.append(f"<th>{html.escape(label)} [{unit}]</th>")
        cells.append(
            f'<td class="v" data-key="{html.escape(key)}" data-value="{html.escape(_raw(v))}" '
            f'data-factor="{factor:g}" title="{html.escape(source)}: {html.escape(key)}">{shown}</td>'
        )
    return (
        f'<table id="headline" class="headline"><thead><tr>{"".join(head)}</tr></thead>'
        f"<tbody><tr>{''.join(cells)}</tr></tbody></table>"
    )


def _verdict(res: Results, plan_status: str) -> str:
    """One sentence: did the plan succeed, did the flight complete and stay in the height window."""
    plan_badge = _badge(plan_status, ("optimal", "acceptable"), ("failed",))
    if res.flight is None:
        ok = plan_status in ("optimal", "acceptable")
        text = "planned; not flown yet (run <code>terrainflight fly</code>)" if ok else "the plan failed"
        return f'<p class="verdict" id="verdict">plan {plan_badge} &nbsp; {text}</p>'
    fl = res.flight
    status = str(fl.get("exit_status", "?"))
    badge = _badge(status, ("complete",), ("crashed", "aborted"))
    h_min = _leaf(fl, "altitude.min_m")
    low = _leaf(fl, "agl.min_m")
    if status != "complete":
        text = html.escape(str(fl.get("reason") or "the flight did not complete"))
    elif isinstance(h_min, int | float) and isinstance(low, int | float) and low < h_min:
        text = f"completed, but went below the window: {low:.2f} m under h\u207b = {h_min:.2f} m"
    else:
        window = f" (window h\u207b = {h_min:.2f} m)" if isinstance(h_min, int | float) else ""
        text = "completed inside the height window" + window
    return f'<p class="verdict" id="verdict">plan {plan_badge} &nbsp; flight {badge} &nbsp; {text}</p>'


def _warnings(res: Results) -> str:
    """The plan's and the flight's warnings (endurance, soft h+, dense check, wind), listed on the first screen.

    They are what a user must act on (another battery, more nodes, a calmer day); in the
    folded tables alone they would go unread.
    """
    items = [("plan", str(w)) for w in res.plan.get("warnings") or []]
    if res.flight is not None:
        items += [("flight", str(w)) for w in res.flight.get("warnings") or []]
    if not items:
        return ""
    lis = "".join(f"<li><b>{src}:</b> {html.escape(text)}</li>" for src, text in items)
    return f'<div id="warnings" class="warnings"><b>Warnings</b><ul>{lis}</ul></div>'


FAULT_EVENT_KINDS = ("fault", "fault_detected", "decision", "ekf", "crash")
"""Event kinds of ``flight.json`` listed on the first screen: injected faults, detections, decisions."""


def _events(res: Results, kinds: Sequence[str] | None, div_id: str, title: str) -> str:
    """The flight's events of ``kinds`` (all with None) as a list with their times [s]; '' without any."""
    if res.flight is None:
        return ""
    events = [e for e in res.flight.get("events") or [] if kinds is None or e.get("kind") in kinds]
    if not events:
        return ""
    lis = "".join(
        f"<li><b>t = {float(e.get('t', math.nan)):.2f} s</b> {html.escape(str(e.get('kind', '')))}: "
        f"{html.escape(str(e.get('detail', '')))}</li>"
        for e in events
    )
    return f'<div id="{div_id}"><b>{html.escape(title)}</b><ul>{lis}</ul></div>'


def build_report(out_dir: str | Path, self_contained: bool = False) -> Path:
    """Write all figures and ``report.html`` into a result folder.

    Parameters
    ----------
    out_dir : str or Path
        A folder with ``plan.json`` and ``trajectory.csv`` (and optionally the
        flight files).
    self_contained : bool
        Inline plotly.js and the figures, so the one file works anywhere (to mail it).
        By default the page refers to the PNGs beside it and to ``plotly.min.js``,
        written beside it too: a small page that works offline from its folder.

    Returns
    -------
    Path
        ``out_dir / "report.html"``.

    Raises
    ------
    InputError
        The folder holds no results, or a result file is malformed.
    """
    res = load_results(out_dir)
    assets = report_assets(res.folder, self_contained)
    figures = _plan_figures(res) + _flight_figures(res)
    by_name = {p.name: p for p in figures}
    plan_status = str(res.plan.get("status", "?"))
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>terrainflight report: {html.escape(res.name)}</title>",
        f"<style>{CSS}</style></head><body>",
        f"<h1>terrainflight report: {html.escape(res.name)}</h1>",
    ]
    # ---- first screen: the answer (a compare folder's table and plot first) --
    parts.append(compare_section(res.folder, assets.image_src))
    parts.append(_verdict(res, plan_status))
    parts.append(_warnings(res))
    parts.append(_events(res, FAULT_EVENT_KINDS, "fault-events", "Faults and decisions"))
    parts.append(_headline(res))
    agl_png = by_name.get("flight_agl.png") or by_name.get("plan_agl.png")
    parts.append('<div class="first"><div>')
    parts.append(_plotly_view(res, assets.include_plotlyjs))
    parts.append(f"<small>Drag to rotate, scroll to zoom; {html.escape(assets.offline_note)}.</small>")
    parts.append("</div><div>")
    if agl_png is not None:
        parts.append(_img(agl_png, CAPTIONS.get(agl_png.name, agl_png.name), assets))
    parts.append("</div></div>")
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    parts.append(f"<p><small>folder <code>{html.escape(str(res.folder))}</code>, written {stamp}</small></p>")

    # ---- below, folded: everything else -------------------------------------
    parts.append('<details id="summary-tables"><summary>All figures of the JSON files</summary>')
    if res.flight is not None:
        parts.append("<h3>Flight (<code>flight.json</code>)</h3>")
        parts.append(_table(flatten_summary(res.flight), "flight-summary"))
    parts.append("<h3>Plan (<code>plan.json</code>)</h3>")
    parts.append(_table(flatten_summary(res.plan), "plan-summary"))
    parts.append("</details>")
    all_events = _events(res, None, "events", "Events of flight.json")
    if all_events:
        parts.append(f'<details id="flight-events"><summary>Events</summary>{all_events}</details>')

    parts.append('<details id="figures"><summary>Figures</summary>')
    for p in figures:
        if p is not agl_png:
            parts.append(_img(p, CAPTIONS.get(p.name, p.name), assets))
    parts.append("</details>")

    parts.append('<details id="mission"><summary>Mission settings</summary>')
    mission = {k: v for k, v in res.mission.items() if k != "source"}
    if mission:
        parts.append(
            f"<pre>{html.escape(yaml.dump(mission, Dumper=_MissionDumper, sort_keys=False, width=100))}</pre>"
        )
    else:
        parts.append("<p>plan.json carries no mission.</p>")
    parts.append("</details>")
    parts.append("</body></html>")
    text = "\n".join(parts)
    path = res.folder / REPORT_HTML
    assets.prepare()  # what the page refers to exists before the page does
    atomic_write(path, lambda fh: fh.write(text))
    return path
