"""Figures and a self-contained HTML report of a result folder.

Everything here only *reads* result files (``plan.json``, ``trajectory.csv``,
``terrain.npz``, ``flight.json``, ``flight.csv``; see ARCHITECTURE.md) through
:func:`terrainflight.io.results.load_results`; numerical modules never import this
one, so matplotlib stays out of planning and flying.

* :func:`plan_figures` -- 3-D path over the terrain, top-down map with the
  waypoints and their tolerance circles, height above terrain with the
  h-/h+ band, speeds / thrust / attitude / acceleration against their limits.
* :func:`flight_figures` -- 3-D and top-down flown path with the plan, height
  above terrain with the phases shaded, tracking error, MPC solve times,
  estimated against true external force. Returns ``[]`` for a plan-only folder.
* :func:`build_report` -- both, plus ``report.html``: the PNGs embedded
  (base64), the summary figures of ``plan.json`` / ``flight.json``, the mission
  settings and an interactive plotly 3-D view with plotly.js inlined, so the one
  file works offline.
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from matplotlib.axes import Axes
from matplotlib.cm import ScalarMappable
from matplotlib.colors import LightSource, LinearSegmentedColormap, Normalize
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Patch

from terrainflight._util.files import atomic_write
from terrainflight.errors import InputError
from terrainflight.io.results import Results, load_results

REPORT_HTML = "report.html"
DPI = 110
PLAN_COLOUR = "#d62728"
FLIGHT_COLOUR = "#1f77b4"
BAND_COLOUR = "#2ca02c"
PHASE_COLOURS = (
    "#fdd9a0",
    "#d6e9f8",
    "#e5d8f0",
    "#f1e8c6",
    "#f8d6d6",
    "#e6e6e6",
)  # no green: the band is green
_MAP_COLOURS = ("#e8f0d8", "#c9d9a6", "#d8c79a", "#b89a7a", "#f2efe9")  # valley green to rock and snow
_MAP_CMAP = LinearSegmentedColormap.from_list("tf_map", list(_MAP_COLOURS))
#: per-step MPC solve time columns looked for in flight.csv [ms]
SOLVE_TIME_COLUMNS = ("solve_time_ms", "mpc_solve_ms", "mpc_solve_time_ms", "mpc_ms")


# --------------------------------------------------------------------------- #
# helpers
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class _Limits:
    """Planner limits (Table 1) read from the mission's vehicle, if it resolves."""

    vxy: float | None = None
    vz: float | None = None
    thrust: tuple[float, float] | None = None
    tilt_deg: float | None = None
    accel: float | None = None
    yaw_rate_dps: float | None = None


def _limits(res: Results) -> _Limits:
    vehicle = res.mission.get("vehicle")
    if vehicle is None:
        return _Limits()
    try:
        from terrainflight.vehicles.params import resolve_vehicle

        lim = resolve_vehicle(vehicle).planner_limits
    except Exception:  # a vehicle file that moved, or an older preset name: plot without limits
        return _Limits()
    return _Limits(
        vxy=lim.vxy_max_mps,
        vz=lim.vz_max_mps,
        thrust=(lim.thrust_min_mps2, lim.thrust_max_mps2),
        tilt_deg=lim.tilt_max_deg,
        accel=lim.accel_max_mps2,
        yaw_rate_dps=lim.yaw_rate_max_dps,
    )


def _save(fig: Figure, path: Path) -> Path:
    atomic_write(path, lambda fh: fig.savefig(fh, format="png", dpi=DPI), binary=True)
    return path


def _region(res: Results, margin: float = 40.0) -> tuple[float, float, float, float]:
    """Map window ``(x0, x1, y0, y1)`` [m] around the paths, inside the terrain grid."""
    xs = [res.trajectory["x"]]
    ys = [res.trajectory["y"]]
    if res.flight_log is not None:
        xs.append(res.flight_log["x"])
        ys.append(res.flight_log["y"])
    x = np.concatenate(xs)
    y = np.concatenate(ys)
    x0, x1 = np.nanmin(x) - margin, np.nanmax(x) + margin
    y0, y1 = np.nanmin(y) - margin, np.nanmax(y) + margin
    if res.terrain is not None:
        g = res.terrain
        x0, x1 = max(x0, g.x[0]), min(x1, g.x[-1])
        y0, y1 = max(y0, g.y[0]), min(y1, g.y[-1])
    return float(x0), float(x1), float(y0), float(y1)


def _terrain_window(res: Results, max_cells: int = 160) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Terrain nodes inside :func:`_region`, subsampled to at most ``max_cells`` per side."""
    g = res.terrain
    if g is None:
        return None
    x0, x1, y0, y1 = _region(res)
    i = np.flatnonzero((g.x >= x0) & (g.x <= x1))
    j = np.flatnonzero((g.y >= y0) & (g.y <= y1))
    if i.size < 2 or j.size < 2:
        return None
    si = max(1, math.ceil(i.size / max_cells))
    sj = max(1, math.ceil(j.size / max_cells))
    i, j = i[::si], j[::sj]
    return g.x[i], g.y[j], g.z[np.ix_(j, i)]


def _agl_series(res: Results, cols: Mapping[str, np.ndarray]) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Height above the clearance surface (what h- bounds) and above the ground below, the DEM's
    surface under the vehicle (what h+ bounds and desired_m refers to) [m]."""
    above_clear = None
    if "clearance_z" in cols and cols["clearance_z"].dtype != object:
        above_clear = cols["z"] - cols["clearance_z"]
    elif res.terrain is not None:
        above_clear = cols["z"] - res.terrain.clearance(cols["x"], cols["y"])
    if "terrain_z" in cols and cols["terrain_z"].dtype != object:
        above_raw = cols["z"] - cols["terrain_z"]
    elif res.terrain is not None:
        above_raw = cols["z"] - res.terrain.height(cols["x"], cols["y"])
    else:
        above_raw = cols.get("agl")
    return above_clear, above_raw


CLEARANCE_COLOUR = "tab:purple"
"""Colour of the height above the clearance surface and of its bound h-."""
GROUND_COLOUR = "0.2"
"""Colour of the height above the ground below and of its bound h+."""


def _band(ax: Axes, res: Results) -> None:
    """Shade the h-..h+ band and draw each bound in the colour of the height it bounds: h- above the
    footprint clearance surface, h+ and h_des above the ground below."""
    h_min, h_des, h_max = res.altitude_window()
    if h_min is not None:
        top = h_max if h_max is not None else ax.get_ylim()[1]
        span = ax.axhspan(h_min, top, color=BAND_COLOUR, alpha=0.12, lw=0, zorder=0)
        if h_max is None:
            # no upper bound: the allowed region runs to the top of the axes, whatever the
            # data later make that; follow the limits instead of freezing today's
            span.set_height(0.0)

            def follow(axes: Axes) -> None:
                span.set_height(max(0.0, max(axes.get_ylim()) - h_min))

            ax.callbacks.connect("ylim_changed", follow)
        ax.axhline(
            h_min,
            color=CLEARANCE_COLOUR,
            lw=1.1,
            zorder=1,
            label=f"h\u207b = {h_min:g} m (above clearance surface)",
        )
        if h_max is not None:
            ax.axhline(
                h_max,
                color=GROUND_COLOUR,
                lw=1.1,
                zorder=1,
                label=f"h\u207a = {h_max:g} m (above the ground below)",
            )
        else:
            ax.plot([], [], color=GROUND_COLOUR, lw=0, label="no h\u207a")
    if h_des is not None:
        ax.axhline(
            h_des, color="k", ls="--", lw=0.9, label=f"desired h = {h_des:g} m (above the ground)", zorder=1
        )


def _phases(res: Results) -> list[tuple[str, float, float]]:
    out = []
    for p in (res.flight or {}).get("phases") or []:
        try:
            name, a, b = str(p["name"]), float(p["start"]), float(p["end"])
        except (KeyError, TypeError, ValueError):
            continue
        if math.isfinite(a) and math.isfinite(b) and b > a:
            out.append((name, a, b))
    if not out and res.flight_log is not None and "phase" in res.flight_log:
        ph, t = res.flight_log["phase"], res.flight_log["t"]
        start = 0
        for k in range(1, len(ph) + 1):
            if k == len(ph) or ph[k] != ph[start]:
                out.append((str(ph[start]), float(t[start]), float(t[k - 1])))
                start = k
    return out


def _shade_phases(
    axes: Iterable[Axes],
    phases: Sequence[tuple[str, float, float]],
    label_top: bool = True,
    min_label_width: float = 0.06,
) -> None:
    """Shade each phase; name it above the first axes when it spans ``min_label_width`` of the flight
    (narrower phases are named in the legend only, so labels do not overlap)."""
    names = list(dict.fromkeys(n for n, _, _ in phases))
    colour = {n: PHASE_COLOURS[i % len(PHASE_COLOURS)] for i, n in enumerate(names)}
    axes = list(axes)
    for ax in axes:
        for name, a, b in phases:
            ax.axvspan(a, b, color=colour[name], alpha=0.6, lw=0, zorder=0)
    if label_top and axes and phases:
        ax = axes[0]
        span = max(b for _, _, b in phases) - min(a for _, a, _ in phases)
        for name, a, b in phases:
            if b - a < min_label_width * span:
                continue
            ax.text(
                (a + b) / 2,
                1.01,
                name,
                transform=ax.get_xaxis_transform(),
                ha="center",
                va="bottom",
                fontsize=8,
            )


def _phase_legend(phases: Sequence[tuple[str, float, float]]) -> list[Patch]:
    names = list(dict.fromkeys(n for n, _, _ in phases))
    return [
        Patch(color=PHASE_COLOURS[i % len(PHASE_COLOURS)], alpha=0.6, label=f"phase: {n}")
        for i, n in enumerate(names)
    ]


def _waypoint_times(res: Results) -> list[float]:
    try:
        idx = res.waypoint_indices()
    except InputError:
        return []
    return [float(res.trajectory["t"][k]) for k in idx]


def _mark_waypoints(ax: Axes, times: Sequence[float]) -> None:
    for i, t in enumerate(times):
        ax.axvline(t, color="0.4", lw=0.7, ls=":", zorder=1)
        ax.text(t, 0.02, f" WP{i}", transform=ax.get_xaxis_transform(), fontsize=7, va="bottom", color="0.3")


# --------------------------------------------------------------------------- #
# shared figures
# --------------------------------------------------------------------------- #
def _exaggeration(horizontal: float, vertical: float) -> float:
    """Vertical exaggeration that makes the relief at least a quarter of the horizontal extent (1 if <1.5)."""
    k = 0.25 * horizontal / max(vertical, 1e-3)
    return 1.0 if k < 1.5 else float(k)


def _fig_3d(res: Results, title: str, with_flight: bool) -> Figure:
    fig = Figure(figsize=(9.0, 6.5))
    ax = fig.add_subplot(projection="3d")
    win = _terrain_window(res)
    tr = res.trajectory
    zs = [tr["z"]]
    if win is not None:
        x, y, z = win
        xx, yy = np.meshgrid(x, y)
        rgb = _hillshade(x, y, z)[0]
        ax.plot_surface(
            xx,
            yy,
            z,
            facecolors=rgb,
            shade=False,
            alpha=0.8,
            linewidth=0,
            antialiased=True,
            rcount=80,
            ccount=80,
        )
        zs.append(z.ravel())
    elif "terrain_z" in tr:
        ax.plot(
            tr["x"], tr["y"], tr["terrain_z"], color="saddlebrown", lw=1.0, label="terrain under the plan"
        )
    ax.plot(tr["x"], tr["y"], tr["z"], color=PLAN_COLOUR, lw=2.6, label="planned path", zorder=10)
    if with_flight and res.flight_log is not None:
        fl = res.flight_log
        ax.plot(fl["x"], fl["y"], fl["z"], color=FLIGHT_COLOUR, lw=1.0, label="flown path", zorder=11)
        zs.append(fl["z"])
    try:
        wps = res.waypoints_local()
        k = res.waypoint_indices()
        ax.scatter(
            wps[:, 0], wps[:, 1], tr["z"][k], color="k", s=30, depthshade=False, label="waypoints", zorder=12
        )
        for i, w in enumerate(wps):
            ax.text(w[0], w[1], tr["z"][k[i]] + 4.0, f"WP{i}", fontsize=8, zorder=13)
    except InputError:
        pass
    x0, x1, y0, y1 = _region(res)
    zall = np.concatenate(zs)
    z0, z1 = float(np.nanmin(zall)), float(np.nanmax(zall))
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_zlim(z0, z1)
    dx, dy, dz = x1 - x0, y1 - y0, max(z1 - z0, 1e-3)
    exag = _exaggeration(max(dx, dy), dz)
    ax.set_box_aspect((dx, dy, dz * exag), zoom=1.08)
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_zlabel("elevation [m]")
    ax.view_init(elev=28, azim=-120)
    note = f" (vertical exaggeration \u00d7{exag:.1f})" if exag > 1.05 else ""
    ax.set_title(title + note, fontsize=11)
    ax.legend(loc="upper left", fontsize=8)
    fig.subplots_adjust(left=0.04, right=0.97, bottom=0.02, top=0.94)
    return fig


def _hillshade(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, Normalize, float, float]:
    """Hillshaded terrain colours (ny, nx, 4), their elevation scale, and the grid spacing east, north [m]."""
    dxg = float(np.mean(np.diff(x))) if x.size > 1 else 1.0
    dyg = float(np.mean(np.diff(y))) if y.size > 1 else 1.0
    norm = Normalize(vmin=float(np.nanmin(z)), vmax=float(np.nanmax(z)))
    rgb = LightSource(azdeg=315, altdeg=45).shade(
        z, cmap=_MAP_CMAP, norm=norm, blend_mode="soft", vert_exag=1.0, dx=dxg, dy=dyg
    )
    return rgb, norm, dxg, dyg


def _map(ax: Axes, res: Results, colorbar: bool = True) -> None:
    """Hillshade and contours of the terrain window, metres on both axes."""
    win = _terrain_window(res, max_cells=400)
    x0, x1, y0, y1 = _region(res)
    if win is not None:
        x, y, z = win
        rgb, norm, dxg, dyg = _hillshade(x, y, z)
        ax.imshow(
            rgb,
            extent=(x[0] - dxg / 2, x[-1] + dxg / 2, y[0] - dyg / 2, y[-1] + dyg / 2),
            origin="lower",
            interpolation="bilinear",
            zorder=0,
        )
        if colorbar:
            cb = ax.figure.colorbar(ScalarMappable(norm=norm, cmap=_MAP_CMAP), ax=ax, shrink=0.8, pad=0.02)
            cb.set_label("terrain elevation [m]")
        relief = float(np.nanmax(z) - np.nanmin(z))
        step = next((s for s in (1, 2, 5, 10, 20, 50, 100, 200) if relief / s <= 15), 500)
        levels = np.arange(math.floor(np.nanmin(z) / step) * step, np.nanmax(z) + step, step)
        cs = ax.contour(x, y, z, levels=levels, colors="0.25", linewidths=0.5, alpha=0.8, zorder=1)
        ax.clabel(cs, fontsize=7, fmt=lambda v: f"{v:.0f} m")
        ax.text(
            0.01, 0.01, f"contours every {step} m", transform=ax.transAxes, fontsize=7, color="0.2",
            bbox={"facecolor": "white", "alpha": 0.7, "lw": 0},
        )  # fmt: skip
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")


def _fig_topdown(res: Results, title: str, with_flight: bool) -> Figure:
    try:
        wps = res.waypoints_local()
    except InputError:
        wps = np.zeros((0, 2))
    n = len(wps)
    x0, x1, y0, y1 = _region(res)
    map_h = float(np.clip(7.6 * (y1 - y0) / max(x1 - x0, 1e-9), 3.0, 8.0))  # map height [in] at its aspect
    zoom_h = 2.4 if n else 0.0
    fig = Figure(figsize=(10.0, map_h + zoom_h + 1.2))
    gs = fig.add_gridspec(2 if n else 1, max(n, 1), height_ratios=[map_h, zoom_h] if n else [1.0])
    ax = fig.add_subplot(gs[0, :])
    _map(ax, res)
    tr = res.trajectory
    fl = res.flight_log if with_flight else None
    ax.plot(tr["x"], tr["y"], color=PLAN_COLOUR, lw=1.8, label="planned path", zorder=3)
    if fl is not None:
        ax.plot(fl["x"], fl["y"], color=FLIGHT_COLOUR, lw=1.0, label="flown path", zorder=4)
    sigma = res.waypoint_tolerance_m()
    for i, w in enumerate(wps):
        ax.plot(*w, "o", ms=6, mfc="white", mec="k", zorder=5, label="waypoints" if i == 0 else None)
        ax.annotate(f"WP{i}", w, xytext=(6, 6), textcoords="offset points", fontsize=9, zorder=6)
        if sigma:
            ax.add_patch(Circle(w, sigma, fill=False, ec="k", lw=0.8, zorder=5))
    ax.plot(
        [],
        [],
        "o",
        ms=8,
        mfc="none",
        mec="k",
        label=f"tolerance \u03c3 = {sigma:g} m (zoomed below)" if sigma else None,
    )
    ax.set_title(title, fontsize=11)
    ax.legend(loc="upper right", fontsize=8, framealpha=0.9)
    # one zoom per waypoint: the tolerance circle is too small to see on the map
    half = max(3.0 * (sigma or 0.5), 2.0)
    for i, w in enumerate(wps):
        z = fig.add_subplot(gs[1, i])
        z.plot(tr["x"], tr["y"], color=PLAN_COLOUR, lw=1.5, marker=".", ms=3)
        if fl is not None:
            z.plot(fl["x"], fl["y"], color=FLIGHT_COLOUR, lw=1.0)
        if sigma:
            z.add_patch(Circle(w, sigma, fill=True, fc=BAND_COLOUR, alpha=0.15, ec="k", lw=0.8))
        z.plot(*w, "+", color="k", ms=10)
        z.set_xlim(w[0] - half, w[0] + half)
        z.set_ylim(w[1] - half, w[1] + half)
        z.set_aspect("equal")
        miss = float(np.min(np.hypot(tr["x"] - w[0], tr["y"] - w[1])))
        text = f"WP{i}: plan passes {miss:.2f} m away"
        worst = miss
        if fl is not None:
            fmiss = float(np.nanmin(np.hypot(fl["x"] - w[0], fl["y"] - w[1])))
            text = f"WP{i}: plan {miss:.2f} m, flight {fmiss:.2f} m away"
            worst = max(miss, fmiss)
        ok = worst <= (sigma or 0.5) * (1 + 1e-3) + 1e-6  # the planner may use the tolerance in full
        z.set_title(text, fontsize=9, color="k" if ok else "tab:red")
        z.tick_params(labelsize=7)
        z.set_xlabel("east [m]", fontsize=8)
        if i == 0:
            z.set_ylabel("north [m]", fontsize=8)
    total = map_h + zoom_h + 1.2
    fig.subplots_adjust(
        left=0.08, right=0.98, bottom=0.55 / total, top=1 - 0.4 / total, hspace=0.32, wspace=0.35
    )
    return fig


# --------------------------------------------------------------------------- #
# plan figures
# --------------------------------------------------------------------------- #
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
    fig.align_ylabels()
    fig.subplots_adjust(left=0.09, right=0.98, bottom=0.08, top=0.94, hspace=0.25)
    return fig


def _fit_band_ylim(ax: Axes, series: Sequence[np.ndarray | None], res: Results) -> None:
    vals = [s[np.isfinite(s)] for s in series if s is not None]
    h_min, _, h_max = res.altitude_window()
    lo = min([float(v.min()) for v in vals if v.size] + ([h_min] if h_min is not None else []))
    hi = max([float(v.max()) for v in vals if v.size] + ([h_max] if h_max is not None else []))
    pad = 0.25 * max(hi - lo, 0.5)
    ax.set_ylim(lo - pad, hi + 1.6 * pad)  # room for the legend above the band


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


# --------------------------------------------------------------------------- #
# flight figures
# --------------------------------------------------------------------------- #
def _fig_flight_agl(res: Results) -> Figure:
    fl = res.flight_log
    assert fl is not None
    t = fl["t"]
    fig = Figure(figsize=(10.0, 4.8))
    ax = fig.subplots()
    phases = _phases(res)
    _shade_phases([ax], phases)
    _band(ax, res)
    above_clear, above_raw = _agl_series(res, fl)
    if above_raw is not None:
        ax.plot(t, above_raw, color=GROUND_COLOUR, lw=1.2, label="flown, above the ground below (h\u207a)")
    if above_clear is not None:
        ax.plot(
            t, above_clear, color=CLEARANCE_COLOUR, lw=1.0, label="flown, above clearance surface (h\u207b)"
        )
    ax.set_xlabel("time [s]")
    ax.set_ylabel("height above terrain [m]")
    ax.set_title("Height above terrain in flight", fontsize=11, pad=18)
    _fit_band_ylim(ax, [above_clear, above_raw], res)
    handles, _ = ax.get_legend_handles_labels()
    ax.legend(handles=handles + _phase_legend(phases), loc="upper right", fontsize=7, ncol=3, framealpha=0.9)
    ax.set_xlim(t[0], t[-1])
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.11, top=0.9)
    return fig


def _fig_tracking(res: Results) -> Figure:
    fl = res.flight_log
    assert fl is not None
    t = fl["t"]
    fig = Figure(figsize=(10.0, 6.0))
    a1, a2 = fig.subplots(2, 1, sharex=True)
    phases = _phases(res)
    _shade_phases([a1, a2], phases)
    if all(k in fl for k in ("x_ref", "y_ref", "z_ref")):
        ex, ey, ez = fl["x"] - fl["x_ref"], fl["y"] - fl["y_ref"], fl["z"] - fl["z_ref"]
        a1.plot(t, np.sqrt(ex**2 + ey**2 + ez**2), color="k", lw=1.0, label="|p - p_ref| (3-D)")
        a1.plot(t, np.hypot(ex, ey), color=FLIGHT_COLOUR, lw=0.8, label="horizontal")
        a1.plot(t, ez, color="tab:purple", lw=0.8, label="vertical z - z_ref")
    tk = (res.flight or {}).get("tracking") or {}
    if isinstance(tk.get("rms_m"), int | float):
        a1.axhline(
            tk["rms_m"], color="tab:red", ls="--", lw=0.9, label=f"RMS {tk['rms_m']:.3f} m (flight.json)"
        )
    a1.set_ylabel("tracking error [m]")
    a1.set_title("Tracking error against the reference", fontsize=11, pad=18)
    h, _ = a1.get_legend_handles_labels()
    a1.legend(handles=h + _phase_legend(phases), loc="upper right", fontsize=7, ncol=3, framealpha=0.9)
    lo, hi = a1.get_ylim()
    a1.set_ylim(lo, hi + 0.4 * (hi - lo))
    if all(k in fl for k in ("x_est", "y_est", "z_est")):
        e = np.sqrt(
            (fl["x_est"] - fl["x"]) ** 2 + (fl["y_est"] - fl["y"]) ** 2 + (fl["z_est"] - fl["z"]) ** 2
        )
        a2.plot(t, e * 100.0, color="tab:green", lw=0.8, label="|p_est - p| (estimate vs true)")
        a2.legend(loc="upper right", fontsize=7)
    a2.set_ylabel("estimate error [cm]")
    a2.set_xlabel("time [s]")
    a2.set_xlim(t[0], t[-1])
    _shade_phases([], phases)
    fig.align_ylabels()
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.09, top=0.92, hspace=0.12)
    return fig


def _fig_mpc(res: Results) -> Figure:
    fl = res.flight_log
    assert fl is not None
    stats = ((res.flight or {}).get("mpc") or {}).get("solve_time_ms") or {}
    col = next((c for c in SOLVE_TIME_COLUMNS if c in fl and fl[c].dtype != object), None)
    fig = Figure(figsize=(10.0, 4.2))
    if col is not None:
        a1, a2 = fig.subplots(1, 2, gridspec_kw={"width_ratios": [2.2, 1.0]})
        phases = _phases(res)
        _shade_phases([a1], phases, min_label_width=0.12)
        a1.plot(fl["t"], fl[col], ".", ms=1.5, color="k", label="per control step")
        a1.set_xlabel("time [s]")
        a1.set_ylabel("MPC solve time [ms]")
        a1.set_xlim(fl["t"][0], fl["t"][-1])
        v = fl[col][np.isfinite(fl[col])]
        a2.hist(v, bins=60, color="0.5")
        a2.set_xlabel("MPC solve time [ms]")
        a2.set_ylabel("control steps")
        for (k, c), ls in zip(
            (("p50", "tab:blue"), ("p99", "tab:orange"), ("max", "tab:red")), ("-", "--", ":"), strict=True
        ):
            if isinstance(stats.get(k), int | float):
                a2.axvline(stats[k], color=c, ls=ls, lw=1.2, label=f"{k} {stats[k]:.2f} ms")
                a1.axhline(stats[k], color=c, ls=ls, lw=1.0)
        h, _ = a1.get_legend_handles_labels()
        a1.legend(handles=h + _phase_legend(phases), loc="upper right", fontsize=7, ncol=2)
        a2.legend(fontsize=7)
        period = 1e3 / float((res.mission.get("controller") or {}).get("rate_hz") or 50.0)
        a1.axhline(period, color="tab:red", lw=1.2, label="control period")
        a1.text(
            fl["t"][0], period, f" control period {period:.0f} ms", va="bottom", fontsize=7, color="tab:red"
        )
        _lo, hi = a1.get_ylim()
        a1.set_ylim(0, 1.35 * max(hi, period * 1.15))  # room for the legend above the points
        fig.suptitle("MPC solve time per control step (measured on the simulation machine)", fontsize=11)
    else:
        ax = fig.subplots()
        keys = [k for k in ("p50", "p99", "max") if isinstance(stats.get(k), int | float)]
        ax.bar(keys, [stats[k] for k in keys], color=["tab:blue", "tab:orange", "tab:red"][: len(keys)])
        for i, k in enumerate(keys):
            ax.text(i, stats[k], f"{stats[k]:.2f} ms", ha="center", va="bottom", fontsize=8)
        ax.set_ylabel("MPC solve time [ms]")
        ax.set_title("MPC solve time (flight.json; per-step times not in flight.csv)", fontsize=11)
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.14, top=0.88, wspace=0.25)
    return fig


def _fig_force(res: Results) -> Figure:
    fl = res.flight_log
    assert fl is not None
    t = fl["t"]
    fig = Figure(figsize=(10.0, 7.0))
    axes = fig.subplots(3, 1, sharex=True)
    phases = _phases(res)
    _shade_phases(axes, phases)
    for ax, c in zip(axes, "xyz", strict=True):
        if f"f{c}_true" in fl:
            ax.plot(t, fl[f"f{c}_true"], color="k", lw=0.8, label="true (simulated wind and disturbance)")
        if f"f{c}_est" in fl:
            ax.plot(t, fl[f"f{c}_est"], color="tab:orange", lw=1.0, label="EKF estimate")
        ax.set_ylabel(f"F_{c} [N]")
    rms = ((res.flight or {}).get("ekf") or {}).get("force_rms_error_n")
    extra = f" (RMS error {rms:.3f} N)" if isinstance(rms, int | float) else ""
    axes[0].set_title(f"External force, ENU: EKF estimate against truth{extra}", fontsize=11, pad=18)
    h, _ = axes[0].get_legend_handles_labels()
    axes[0].legend(handles=h + _phase_legend(phases), loc="upper right", fontsize=7, ncol=3, framealpha=0.9)
    lo, hi = axes[0].get_ylim()
    axes[0].set_ylim(lo, hi + 0.4 * (hi - lo))
    axes[-1].set_xlabel("time [s]")
    axes[-1].set_xlim(t[0], t[-1])
    fig.align_ylabels()
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.08, top=0.93, hspace=0.1)
    return fig


def flight_figures(out_dir: str | Path) -> list[Path]:
    """Write the flight's figures into ``out_dir`` and return their paths (``[]`` without a flight).

    Figures: ``flight_3d.png``, ``flight_topdown.png``, ``flight_agl.png``,
    ``flight_tracking.png``, ``flight_mpc.png``, ``flight_force.png``.
    """
    res = load_results(out_dir)
    return _flight_figures(res)


def _flight_figures(res: Results) -> list[Path]:
    if not res.has_flight:
        return []
    out = res.folder
    status = (res.flight or {}).get("exit_status", "?")
    return [
        _save(
            _fig_3d(res, f"Flown path and plan over the terrain ({status})", with_flight=True),
            out / "flight_3d.png",
        ),
        _save(
            _fig_topdown(res, f"Flown path and plan, top view ({status})", with_flight=True),
            out / "flight_topdown.png",
        ),
        _save(_fig_flight_agl(res), out / "flight_agl.png"),
        _save(_fig_tracking(res), out / "flight_tracking.png"),
        _save(_fig_mpc(res), out / "flight_mpc.png"),
        _save(_fig_force(res), out / "flight_force.png"),
    ]


# --------------------------------------------------------------------------- #
# HTML
# --------------------------------------------------------------------------- #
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


def _img(path: Path, caption: str) -> str:
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return (
        f'<figure><img alt="{html.escape(caption)}" src="data:image/png;base64,{data}">'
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


def _plotly_view(res: Results) -> str:
    """An interactive 3-D view (terrain surface, plan, flight, waypoints) as an HTML fragment."""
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
    tr = res.trajectory
    traces.append(
        go.Scatter3d(
            x=tr["x"],
            y=tr["y"],
            z=tr["z"],
            mode="lines",
            name="planned path",
            line={"color": PLAN_COLOUR, "width": 5},
        )
    )
    if res.flight_log is not None:
        fl = res.flight_log
        step = max(1, len(fl["t"]) // 4000)
        traces.append(
            go.Scatter3d(
                x=fl["x"][::step],
                y=fl["y"][::step],
                z=fl["z"][::step],
                mode="lines",
                name="flown path",
                line={"color": FLIGHT_COLOUR, "width": 3},
            )
        )
    try:
        wps = res.waypoints_local()
        k = res.waypoint_indices()
        traces.append(
            go.Scatter3d(
                x=wps[:, 0],
                y=wps[:, 1],
                z=tr["z"][k],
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
        include_plotlyjs=True,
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


def build_report(out_dir: str | Path) -> Path:
    """Write all figures and the self-contained ``report.html`` into a result folder.

    Parameters
    ----------
    out_dir : str or Path
        A folder with ``plan.json`` and ``trajectory.csv`` (and optionally the
        flight files).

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
    # ---- first screen: the answer -----------------------------------------
    parts.append(_verdict(res, plan_status))
    parts.append(_warnings(res))
    parts.append(_headline(res))
    agl_png = by_name.get("flight_agl.png") or by_name.get("plan_agl.png")
    parts.append('<div class="first"><div>')
    parts.append(_plotly_view(res))
    parts.append(
        "<small>Drag to rotate, scroll to zoom; works offline (plotly.js is inside this file).</small>"
    )
    parts.append("</div><div>")
    if agl_png is not None:
        parts.append(_img(agl_png, CAPTIONS.get(agl_png.name, agl_png.name)))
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

    parts.append('<details id="figures"><summary>Figures</summary>')
    for p in figures:
        if p is not agl_png:
            parts.append(_img(p, CAPTIONS.get(p.name, p.name)))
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
    atomic_write(path, lambda fh: fh.write(text))
    return path
