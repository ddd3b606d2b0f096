"""The table and the plot of a ``terrainflight compare`` folder, and its section of the report.

:func:`compare_rows` lays the strategies' figures out as a table (``compare.csv``, the
report), :func:`compare_figure` draws the height above the ground along the track of
every strategy over the terrain profile (``compare_agl.png``), and :func:`compare_section`
is the first section of the folder's ``report.html`` (:func:`terrainflight.io.report.build_report`
calls it when ``compare.json`` is present). The figures themselves are computed by
:mod:`terrainflight.flight.compare`; this module only lays them out.
"""

from __future__ import annotations

import html
import json
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from terrainflight._util.files import atomic_write

COMPARE_JSON = "compare.json"
COMPARE_PNG = "compare_agl.png"
DPI = 110

COLUMNS: tuple[tuple[str, str], ...] = (
    ("strategy", "strategy"),
    ("waypoints", "waypoints"),
    ("exit_status", "exit"),
    ("ground_rms_error_m", "height RMS error [m]"),
    ("ground_min_m", "height min [m]"),
    ("ground_max_m", "height max [m]"),
    ("below_h_min_s", "below h- [s]"),
    ("below_h_min_m", "below h- [m]"),
    ("clearance_violation_s", "below clearance [s]"),
    ("collision", "collision"),
    ("window_s", "survey time [s]"),
    ("distance_m", "survey distance [m]"),
    ("flight_s", "flight time [s]"),
)
"""Key and heading of each column of the table (heights above the ground below)."""


def compare_rows(table: Sequence[Mapping[str, Any]]) -> list[list[Any]]:
    """The table as rows: the keys of :data:`COLUMNS` first, one row per strategy."""
    return [[k for k, _ in COLUMNS], *[[r.get(k) for k, _ in COLUMNS] for r in table]]


def _cell(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.2f}"
    return str(v)


def compare_table_html(table: Sequence[Mapping[str, Any]]) -> str:
    """The table as an HTML ``<table>``."""
    head = "".join(f"<th>{html.escape(h)}</th>" for _, h in COLUMNS)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(_cell(r.get(k)))}</td>" for k, _ in COLUMNS) + "</tr>"
        for r in table
    )
    return f'<table id="compare"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def compare_figure(
    folder: Path,
    tracks: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray]],
    profile: tuple[np.ndarray, np.ndarray],
    desired_m: float,
    title: str = "",
) -> Path:
    """Draw ``compare_agl.png``: altitude over the terrain profile, and height above the ground.

    Parameters
    ----------
    folder : Path
    tracks : mapping
        Strategy name -> ``(s, z, h)``: distance along the mission's waypoint line [m],
        altitude [m] and height above the ground below [m] of the survey window's rows.
    profile : (numpy.ndarray, numpy.ndarray)
        Distance along the line [m] and the terrain height under it [m].
    desired_m : float
        The desired height above the ground [m].
    """
    fig = Figure(figsize=(11, 7), layout="constrained")
    top, bottom = fig.subplots(2, 1, sharex=True, height_ratios=(1, 1))
    s, zt = profile
    top.fill_between(s, zt, np.nanmin(zt) - 1.0, color="#c8b89a", alpha=0.7, label="terrain under the line")
    for name, (sx, z, h) in tracks.items():
        top.plot(sx, z, lw=1.0, label=name)
        bottom.plot(sx, h, lw=1.0, label=name)
    bottom.axhline(desired_m, color="k", ls="--", lw=0.8, label="desired")
    bottom.axhline(0.0, color="#8c564b", lw=0.8)
    top.set_ylabel("altitude [m]")
    bottom.set_ylabel("height above the ground below [m]")
    bottom.set_xlabel("distance along the mission's waypoint line [m]")
    top.legend(loc="upper right", fontsize=8, ncols=2)
    bottom.legend(loc="upper right", fontsize=8, ncols=4)
    if title:
        top.set_title(title)
    path = folder / COMPARE_PNG
    atomic_write(path, lambda fh: fig.savefig(fh, format="png", dpi=DPI), binary=True)
    return path


def compare_section(folder: Path, image_src: Callable[[Path], str]) -> str:
    """The report's first section for a compare folder: the table and the plot ('' without ``compare.json``).

    Parameters
    ----------
    folder : Path
        The compare folder.
    image_src : callable
        The ``src`` of the plot's ``<img>`` from its path: the report's choice between
        linking the PNG beside the page and inlining it
        (:meth:`terrainflight.io.report.html.ReportAssets.image_src`).
    """
    path = folder / COMPARE_JSON
    if not path.is_file():
        return ""
    doc = json.loads(path.read_text())
    parts = [
        '<section id="compare-section"><h2>Side by side: the same mission, wind and seed flown several ways</h2>',
        compare_table_html(doc.get("strategies", [])),
        f"<p><small>Heights above the ground below over the survey window ({html.escape(str(doc.get('window', '')))}); "
        f"desired {doc.get('desired_m')} m, h- {doc.get('h_min_m')} m above the clearance surface; "
        f"cruise {doc.get('cruise_mps')} m/s.</small></p>",
    ]
    png = folder / COMPARE_PNG
    if png.is_file():
        parts.append(
            f'<figure><img alt="height above the ground, all strategies" src="{html.escape(image_src(png))}">'
            "<figcaption>Top: altitude of every strategy over the terrain under the mission's line. "
            "Bottom: height above the ground below, against the desired height.</figcaption></figure>"
        )
    parts.append("</section>")
    return "\n".join(parts)
