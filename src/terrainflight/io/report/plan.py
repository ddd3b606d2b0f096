"""The plan's figures: 3-D path and top-down map, height above terrain with the
h-/h+ band (and what the plan says about the raw DEM), speeds / thrust / attitude /
acceleration against their limits.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from terrainflight.io.report.figures import (
    CLEARANCE_COLOUR,
    GROUND_COLOUR,
    PLAN_COLOUR,
    _agl_series,
    _band,
    _fig_3d,
    _fig_topdown,
    _fit_band_ylim,
    _limits,
    _mark_waypoints,
    _save,
    _waypoint_times,
)
from terrainflight.io.results import Results, load_results


def _fig_plan_agl(res: Results) -> Figure:
    tr = res.trajectory
    t = tr["t"]
    fig = Figure(figsize=(10.0, 6.5))
    a1, a2 = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [1.0, 1.3]})
    ground = tr["terrain_z"] if "terrain_z" in tr else None
    if ground is not None:
        a1.fill_between(
            t, np.nanmin(ground) - 2.0, ground, color="tan", alpha=0.7, label="terrain under the path"
        )
    if res.terrain is not None:
        a1.plot(
            t, res.terrain.clearance(tr["x"], tr["y"]), color="saddlebrown", lw=0.8, label="clearance surface"
        )
    a1.plot(t, tr["z"], color=PLAN_COLOUR, lw=1.5, label="planned altitude")
    a1.set_ylabel("elevation [m]")
    a1.set_title("Altitude profile along the plan", fontsize=11)
    a1.legend(loc="upper left", fontsize=8)
    above_clear, above_raw = _agl_series(res, tr)
    _band(a2, res)
    if above_raw is not None:
        a2.plot(
            t, above_raw, color=GROUND_COLOUR, lw=1.4, label="above the ground below (bounded by h\u207a)"
        )
    if above_clear is not None:
        a2.plot(
            t,
            above_clear,
            color=CLEARANCE_COLOUR,
            lw=1.1,
            label="above clearance surface (bounded by h\u207b)",
        )
    for a in (a1, a2):
        _mark_waypoints(a, _waypoint_times(res))
    a2.set_xlabel("time [s]")
    a2.set_ylabel("height above terrain [m]")
    a2.set_title("Height above terrain", fontsize=11)
    _fit_band_ylim(a2, [above_clear, above_raw], res)
    a2.legend(loc="upper right", fontsize=8, ncol=2)
    raw = _raw_dem_note(res.plan.get("agl") or {})
    if raw:
        a2.text(
            0.01,
            0.03,
            raw,
            transform=a2.transAxes,
            fontsize=8,
            va="bottom",
            ha="left",
            bbox={"facecolor": "white", "alpha": 0.85, "edgecolor": "0.7"},
        )
    fig.align_ylabels()
    fig.subplots_adjust(left=0.09, right=0.98, bottom=0.08, top=0.94, hspace=0.25)
    return fig


def _raw_dem_note(agl: dict) -> str:
    """What the plan's ``agl`` says about the raw DEM (its samples interpolated bilinearly, no
    spline): the height above it at the nodes and how far the surface planned on departs from it
    under the path; empty for a plan written without these figures."""
    lo, hi, dep = agl.get("raw_min_m"), agl.get("raw_max_m"), agl.get("raw_departure_max_m")
    if lo is None or hi is None or dep is None:
        return ""
    return (
        f"above the raw DEM at the nodes: {lo:.2f} .. {hi:.2f} m; "
        f"surface planned on departs from the raw DEM by up to {dep:.2f} m under the path"
    )


def _limit_lines(ax: Axes, lo: float | None, hi: float | None, label: str = "limit") -> None:
    for i, v in enumerate(x for x in (lo, hi) if x is not None):
        ax.axhline(v, color="k", ls="--", lw=0.9, label=label if i == 0 else None)


def _fig_plan_limits(res: Results) -> Figure:
    tr = res.trajectory
    t = tr["t"]
    lim = _limits(res)
    fig = Figure(figsize=(10.0, 9.5))
    axes = fig.subplots(4, 1, sharex=True)
    a = axes[0]
    if "vx" in tr:
        a.plot(t, np.hypot(tr["vx"], tr["vy"]), color=PLAN_COLOUR, label="horizontal |v_xy|")
        a.plot(t, tr["vz"], color="tab:purple", label="vertical v_z")
    _limit_lines(a, lim.vxy, None, "horizontal limit")
    if lim.vz is not None:
        a.axhline(lim.vz, color="tab:purple", ls="--", lw=0.9, label="vertical limit \u00b1")
        a.axhline(-lim.vz, color="tab:purple", ls="--", lw=0.9)
    a.set_ylabel("speed [m/s]")
    a.set_title("Planned states and inputs against the planner limits (Table 1)", fontsize=11)
    a = axes[1]
    if "thrust" in tr:
        a.plot(t, tr["thrust"], color=PLAN_COLOUR, label="collective thrust")
    a.axhline(9.80665, color="0.5", lw=0.8, ls=":", label="hover (g)")
    if lim.thrust is not None:
        _limit_lines(a, *lim.thrust, label="thrust bounds")
    a.set_ylabel("thrust [m/s\u00b2]")
    a = axes[2]
    for name, c in (("roll", "tab:blue"), ("pitch", "tab:orange")):
        if name in tr:
            a.plot(t, np.degrees(tr[name]), color=c, label=name)
        if f"{name}_cmd" in tr:
            a.plot(t, np.degrees(tr[f"{name}_cmd"]), color=c, lw=0.8, ls="--", label=f"{name} command")
    if lim.tilt_deg is not None:
        _limit_lines(a, -lim.tilt_deg, lim.tilt_deg, label="tilt limit \u00b1")
    a.set_ylabel("angle [deg]")
    a = axes[3]
    for name, c in (("ax", "tab:blue"), ("ay", "tab:orange"), ("az", "tab:green")):
        if name in tr:
            a.plot(t, tr[name], color=c, lw=1.0, label=name)
    if lim.accel is not None:
        _limit_lines(a, -lim.accel, lim.accel, label="per-axis limit \u00b1")
    a.set_ylabel("acceleration [m/s\u00b2]")
    a.set_xlabel("time [s]")
    for a in axes:
        _mark_waypoints(a, _waypoint_times(res))
        a.legend(loc="upper right", fontsize=7, ncol=3, framealpha=0.9)
        lo, hi = a.get_ylim()
        a.set_ylim(lo, hi + 0.35 * (hi - lo))  # legend room
    fig.align_ylabels()
    fig.subplots_adjust(left=0.09, right=0.98, bottom=0.06, top=0.96, hspace=0.12)
    return fig


def plan_figures(out_dir: str | Path) -> list[Path]:
    """Write the plan's figures into ``out_dir`` and return their paths.

    Figures: ``plan_3d.png``, ``plan_topdown.png``, ``plan_agl.png``,
    ``plan_limits.png``.

    Raises
    ------
    InputError
        The folder holds no plan results.
    """
    res = load_results(out_dir)
    return _plan_figures(res)


def _plan_figures(res: Results) -> list[Path]:
    out = res.folder
    return [
        _save(
            _fig_3d(res, f"Planned path over the terrain: {res.name}", with_flight=False), out / "plan_3d.png"
        ),
        _save(
            _fig_topdown(res, f"Planned path, top view: {res.name}", with_flight=False),
            out / "plan_topdown.png",
        ),
        _save(_fig_plan_agl(res), out / "plan_agl.png"),
        _save(_fig_plan_limits(res), out / "plan_limits.png"),
    ]
