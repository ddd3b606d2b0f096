"""A campaign's summary: ``campaign.json``, an offline ``report.html`` with figures, replay files.

The summary reads only the result table (``results.parquet``): success rate with
a Wilson 95 % interval, collisions (height above the true terrain below 0, or a
crash), window violations (height above the clearance surface below h- - 0.3 m),
the distributions of tracking error, minimum clearance and landing error and how
each depends on every factor, the fault outcomes (continued / landed / crashed /
unfinished, with Wilson intervals) per grid cell, the tracker's counters (EKF
rejections, inflations, re-initializations, QP failures), and the worst runs, each
with its seed and the one ``terrainflight fly`` command that replays it with a
report (its mission file is written to ``DIR/replay/``). A folder written before
the fault and tracker columns existed summarizes with them empty.
"""

from __future__ import annotations

import html
import json
import math
import shlex
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import yaml

from terrainflight._util.files import atomic_write_text
from terrainflight.campaign.run import OUTCOMES, TRACKER_COUNTERS, WINDOW_TOLERANCE_M
from terrainflight.campaign.spec import CampaignSpec, RunSpec, factor_of
from terrainflight.campaign.store import FACTOR_PREFIX
from terrainflight.io.campaign_figures import campaign_figures

Z95 = 1.959963984540054
"""Two-sided 95 % quantile of the standard normal distribution."""

METRICS = {
    "min_clearance_m": "minimum height above the true clearance surface [m]",
    "min_height_above_terrain_m": "minimum height above the true terrain [m]",
    "tracking_rms_m": "tracking error RMS (follow phase) [m]",
    "landing_error_m": "landing error [m]",
}


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95 % by default).

    The bounds always enclose the observed rate: with no successes the lower bound is
    exactly 0 and with all successes the upper bound exactly 1 (the formula gives them
    only up to rounding, which could put 0 outside its own interval).

    Parameters
    ----------
    successes, n : int
        Successes out of ``n`` trials (``n`` may be 0: then ``(0, 1)``).
    z : float
        Normal quantile of the confidence level.
    """
    if n <= 0:
        return (0.0, 1.0)
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    lo = 0.0 if successes <= 0 else min(p, max(0.0, centre - half))
    hi = 1.0 if successes >= n else max(p, min(1.0, centre + half))
    return (lo, hi)


def _rate(k: int, n: int) -> dict[str, Any]:
    lo, hi = wilson_interval(k, n)
    return {"count": k, "n": n, "rate": (k / n) if n else None, "ci95": [lo, hi]}


def _stats(values: list[float | None]) -> dict[str, Any]:
    a = np.array([v for v in values if v is not None and math.isfinite(v)], float)
    if a.size == 0:
        return {"n": 0}
    q = np.percentile(a, [0, 5, 50, 95, 100])
    return {
        "n": int(a.size),
        "min": q[0],
        "p5": q[1],
        "p50": q[2],
        "p95": q[3],
        "max": q[4],
        "mean": float(a.mean()),
    }


def replay_command(out: Path, row: dict[str, Any]) -> str:
    """The ``terrainflight fly`` command that replays a run with a report."""
    rid = row["run_id"]
    mission = out / "replay" / f"{rid}.yaml"
    plan = out / "plans" / row["plan_key"] / "plan.json"
    args = ["terrainflight", "fly", str(mission), "--out", str(out / "replay" / rid)]
    if plan.is_file():
        args += ["--plan", str(plan)]
    return " ".join(shlex.quote(a) for a in args)


def write_replay(out: Path, run: RunSpec) -> Path:
    """Write the run's complete mission as ``DIR/replay/<run_id>.yaml``."""
    head = (
        f"# replay of campaign run {run.run_id} (seed {run.seed}; factors "
        f"{json.dumps(run.values, sort_keys=True)})\n"
    )
    return atomic_write_text(
        out / "replay" / f"{run.run_id}.yaml", head + yaml.safe_dump(run.mission, sort_keys=False)
    )


def _collision_rates(
    rows: list[dict[str, Any]], grid: set[str]
) -> dict[str, list[tuple[str, dict[str, Any]]]]:
    """Per grid factor (sorted), each value in the order of first appearance and its collision rate."""
    out: dict[str, list[tuple[str, dict[str, Any]]]] = {}
    for f in sorted(grid):
        col = FACTOR_PREFIX + f
        groups: dict[str, list[dict[str, Any]]] = {}
        for r in rows:
            groups.setdefault(str(r[col]), []).append(r)
        out[f] = [(label, _rate(sum(bool(r["collision"]) for r in g), len(g))) for label, g in groups.items()]
    return out


def _cells(rows: list[dict[str, Any]], grid: list[str]) -> list[tuple[dict[str, Any], list[dict[str, Any]]]]:
    """The runs by mission and grid cell (the grid factors' values), in the order of first appearance."""
    out: dict[tuple[str, ...], tuple[dict[str, Any], list[dict[str, Any]]]] = {}
    for r in rows:
        label = {"mission": r["mission"], **{f: r.get(FACTOR_PREFIX + f) for f in grid}}
        key = tuple(str(v) for v in label.values())
        out.setdefault(key, (label, []))[1].append(r)
    return list(out.values())


def _outcomes(g: list[dict[str, Any]]) -> dict[str, Any]:
    """Outcome counts of the flown runs of ``g`` with Wilson intervals, detection and heights after the fault.

    Runs of a folder without the outcome column count as ``unknown``.
    """
    flown = [r for r in g if r["status"] == "ok"]
    known = [r for r in flown if r.get("outcome") is not None]
    faulted = [r for r in flown if r.get("fault_time_s") is not None]
    return {
        "runs": len(g),
        "flown": len(flown),
        "unknown": len(flown) - len(known),
        "outcomes": {o: _rate(sum(r["outcome"] == o for r in known), len(known)) for o in OUTCOMES},
        "collisions": _rate(sum(bool(r["collision"]) for r in flown), len(flown)),
        "faulted": len(faulted),
        "detected": _rate(sum(bool(r.get("fault_detected")) for r in faulted), len(faulted)),
        "time_to_detect_s": _stats([r.get("time_to_detect_s") for r in faulted]),
        "min_height_after_fault_m": _stats([r.get("min_height_after_fault_m") for r in faulted]),
    }


def _tracker(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Per counter of :data:`~terrainflight.campaign.run.TRACKER_COUNTERS`: the runs where it is
    above 0 (with a Wilson interval, over the runs that have it) and its total."""
    out: dict[str, Any] = {}
    for k in TRACKER_COUNTERS:
        have = [int(r[k]) for r in rows if r["status"] == "ok" and r.get(k) is not None]
        out[k] = {"runs_with": _rate(sum(v > 0 for v in have), len(have)), "total": sum(have)}
    return out


def varied_factors(spec: CampaignSpec) -> list[str]:
    """The factors that vary (grids and distributions; not constants, not the seed)."""
    return [
        f for f in sorted(spec.factors) if f != "seed" and not isinstance(spec.factors[f], str | float | int)
    ]


def summarize(spec: CampaignSpec, table: pa.Table, out: Path) -> dict[str, Any]:
    """The content of ``campaign.json``."""
    rows = table.to_pylist()
    n = len(rows)
    factors = varied_factors(spec)
    grid = set(spec.grid_factors()) - {"seed"}
    flown = [r for r in rows if r["status"] == "ok"]
    doc: dict[str, Any] = {
        "name": spec.name,
        "runs": n,
        "flown": len(flown),
        "errors": {s: sum(r["status"] == s for r in rows) for s in ("error", "timeout", "plan_failed")},
        "retried": sum((r["attempts"] or 1) > 1 for r in rows),
        "success": _rate(sum(bool(r["success"]) for r in rows), n),
        "collisions": _rate(sum(bool(r["collision"]) for r in rows), n),
        "window_violations": _rate(sum(bool(r["window_violation"]) for r in rows), n),
        "window_tolerance_m": WINDOW_TOLERANCE_M,
        "exit_status": {},
        "metrics": {k: _stats([r[k] for r in flown]) for k in METRICS},
        "factors": {},
        "throughput": {},
    }
    for r in rows:
        key = r["exit_status"] or r["status"]
        doc["exit_status"][key] = doc["exit_status"].get(key, 0) + 1
    for f in factors:
        col = FACTOR_PREFIX + f
        entry: dict[str, Any] = {"kind": "grid" if f in grid else "drawn"}
        if f in grid:
            per: dict[str, Any] = {}
            for r in rows:
                per.setdefault(str(r[col]), []).append(r)
            entry["by_value"] = {
                v: {
                    "runs": len(g),
                    "success": _rate(sum(bool(r["success"]) for r in g), len(g)),
                    "collisions": _rate(sum(bool(r["collision"]) for r in g), len(g)),
                    "window_violations": _rate(sum(bool(r["window_violation"]) for r in g), len(g)),
                    "min_clearance_m": _stats([r["min_clearance_m"] for r in g if r["status"] == "ok"]),
                }
                for v, g in per.items()
            }
            if f == "uncertainty_m":
                zero = [v for v, e in entry["by_value"].items() if e["collisions"]["count"] == 0]
                nums = sorted(float(v) for v in zero if v.replace(".", "", 1).isdigit())
                entry["smallest_value_without_collision"] = nums[0] if nums else None
        doc["factors"][f] = entry
    doc["outcomes"] = {
        "all": _outcomes(rows),
        "cells": [{"cell": label, **_outcomes(g)} for label, g in _cells(rows, sorted(grid))],
    }
    doc["tracker"] = _tracker(rows)
    if "strategy" in spec.factors:
        doc["strategies"] = _by_strategy(rows)
    wall = [r["wall_time_s"] for r in rows if r["wall_time_s"] is not None]
    rtf = [r["real_time_factor"] for r in flown if r["real_time_factor"] is not None]
    doc["throughput"] = {
        "run_wall_time_s": _stats(wall),
        "real_time_factor": _stats(rtf),
    }
    # the worst runs: collisions first, then by clearance
    ranked = sorted(
        flown,
        key=lambda r: (
            not r["collision"],
            not r["window_violation"],
            r["min_clearance_m"] if r["min_clearance_m"] is not None else math.inf,
        ),
    )
    worst = ranked[: spec.file.worst]
    errors = [r for r in rows if r["status"] != "ok"][: spec.file.worst]
    doc["worst"] = [_brief(r, out, factors) for r in worst]
    doc["failed_runs"] = [_brief(r, out, factors) for r in errors]
    return doc


def _by_strategy(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Per strategy (factor ``strategy``): its rates with Wilson intervals, and whether every
    strategy flew the same seeds (common random numbers)."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault(str(r[FACTOR_PREFIX + "strategy"]), []).append(r)
    seeds = {name: sorted(int(r["seed"]) for r in g) for name, g in groups.items()}
    same = len({tuple(v) for v in seeds.values()}) <= 1
    return {
        "common_seeds": same,
        "by_value": {
            name: {
                "runs": len(g),
                "success": _rate(sum(bool(r["success"]) for r in g), len(g)),
                "collisions": _rate(sum(bool(r["collision"]) for r in g), len(g)),
                "window_violations": _rate(sum(bool(r["window_violation"]) for r in g), len(g)),
                "min_clearance_m": _stats([r["min_clearance_m"] for r in g if r["status"] == "ok"]),
                "agl_rms_error_m": _stats([r["agl_rms_error_m"] for r in g if r["status"] == "ok"]),
                "ground_rms_error_m": _stats([r["ground_rms_error_m"] for r in g if r["status"] == "ok"]),
            }
            for name, g in groups.items()
        },
    }


def _brief(r: dict[str, Any], out: Path, factors: list[str]) -> dict[str, Any]:
    return {
        "run_id": r["run_id"],
        "seed": r["seed"],
        "mission": r["mission"],
        "status": r["status"],
        "exit_status": r["exit_status"],
        "error": r["error"],
        "collision": r["collision"],
        "window_violation": r["window_violation"],
        "min_clearance_m": r["min_clearance_m"],
        "min_height_above_terrain_m": r["min_height_above_terrain_m"],
        "tracking_rms_m": r["tracking_rms_m"],
        "outcome": r.get("outcome"),
        "factors": {f: r[FACTOR_PREFIX + f] for f in factors},
        "replay": replay_command(out, r),
    }


def _fmt(v: Any, digits: int = 2) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return html.escape(str(v))


def _pct(rate: dict[str, Any]) -> str:
    if not rate["n"]:
        return "-"
    lo, hi = rate["ci95"]
    return (
        f"{100 * rate['rate']:.1f} % ({rate['count']}/{rate['n']}; 95 % CI {100 * lo:.1f}-{100 * hi:.1f} %)"
    )


def _count(rate: dict[str, Any]) -> str:
    """``k/n (95 % CI lo-hi %)``, or ``-`` for no runs."""
    if not rate["n"]:
        return "-"
    lo, hi = rate["ci95"]
    return f"{rate['count']}/{rate['n']} (95 % CI {100 * lo:.0f}-{100 * hi:.0f} %)"


def _cell_label(cell: dict[str, Any]) -> str:
    rest = [f"{k}={_fmt(v)}" for k, v in cell.items() if k != "mission"]
    return " ".join([str(cell["mission"]), *rest])


def _range(st: dict[str, Any], unit: str, digits: int = 2) -> str:
    """``median (min-max) unit`` of a :func:`_stats` entry, or ``-``."""
    if not st.get("n"):
        return "-"
    return f"{st['p50']:.{digits}f} ({st['min']:.{digits}f}-{st['max']:.{digits}f}) {unit}"


def summary_lines(doc: dict[str, Any]) -> list[str]:
    """The outcome table and the tracker's counters as lines of text (what ``terrainflight campaign`` prints)."""
    lines = []
    for c in doc["outcomes"]["cells"]:
        counts = ", ".join(
            f"{o} {_count(c['outcomes'][o])}"
            for o in OUTCOMES
            if o != "unfinished" or c["outcomes"][o]["count"]
        )
        unknown = f", {c['unknown']} without an outcome (older folder)" if c["unknown"] else ""
        lines.append(f"  {_cell_label(c['cell'])}: {c['flown']} flown: {counts or '-'}{unknown}")
        if c["faulted"]:
            lines.append(
                f"    faults {c['faulted']}, detected {c['detected']['count']}, time to detect "
                f"{_range(c['time_to_detect_s'], 's')}, lowest height above the terrain after the fault "
                f"{_range(c['min_height_after_fault_m'], 'm')}"
            )
    t = doc["tracker"]
    lines.append(
        "  tracker: "
        + ", ".join(
            f"{name} in {t[k]['runs_with']['count']}/{t[k]['runs_with']['n']} runs (total {t[k]['total']})"
            for k, name in (
                ("ekf_reinits", "EKF re-initializations"),
                ("ekf_inflations", "inflations"),
                ("ekf_rejections", "rejections"),
                ("qp_failures", "QP failures"),
            )
        )
    )
    return lines


def _outcomes_html(doc: dict[str, Any]) -> list[str]:
    parts = [
        "<h2>Outcomes</h2><table><tr><th>cell</th><th>flown</th>"
        + "".join(f"<th>{o}</th>" for o in OUTCOMES)
        + "<th>faults detected</th><th>time to detect, median (min-max)</th>"
        "<th>lowest height above the terrain after the fault, median (min-max)</th></tr>"
    ]
    for c in doc["outcomes"]["cells"]:
        parts.append(
            f"<tr><td>{html.escape(_cell_label(c['cell']))}</td><td>{c['flown']}</td>"
            + "".join(f"<td>{_count(c['outcomes'][o])}</td>" for o in OUTCOMES)
            + f"<td>{_count(c['detected'])}</td><td>{_range(c['time_to_detect_s'], 's')}</td>"
            f"<td>{_range(c['min_height_after_fault_m'], 'm')}</td></tr>"
        )
    parts.append(
        "</table><h3>Tracker counters</h3><table><tr><th>counter</th><th>runs with one</th><th>total</th></tr>"
    )
    for k, e in doc["tracker"].items():
        parts.append(f"<tr><td>{k}</td><td>{_count(e['runs_with'])}</td><td>{e['total']}</td></tr>")
    parts.append("</table>")
    return parts


def _html(doc: dict[str, Any], figs: list[tuple[str, str]]) -> str:
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        f"<title>campaign {html.escape(doc['name'])}</title>",
        "<style>body{font-family:sans-serif;max-width:1300px;margin:2em auto;color:#222}"
        "table{border-collapse:collapse;font-size:13px}td,th{border:1px solid #ccc;padding:3px 6px}"
        "code{font-size:12px;word-break:break-all}img{max-width:100%}</style></head><body>",
        f"<h1>Campaign {html.escape(doc['name'])}</h1>",
        "<table>",
        f"<tr><th>runs</th><td>{doc['runs']} ({doc['flown']} flown; errors {doc['errors']}; retried {doc['retried']})</td></tr>",
        f"<tr><th>success</th><td>{_pct(doc['success'])}</td></tr>",
        f"<tr><th>collisions</th><td>{_pct(doc['collisions'])}</td></tr>",
        f"<tr><th>window violations (&lt; h- - {doc['window_tolerance_m']} m)</th><td>{_pct(doc['window_violations'])}</td></tr>",
        f"<tr><th>worst clearance</th><td>{_fmt(doc['metrics']['min_clearance_m'].get('min'))} m above the clearance surface; "
        f"{_fmt(doc['metrics']['min_height_above_terrain_m'].get('min'))} m above the terrain</td></tr>",
        f"<tr><th>exit status</th><td>{html.escape(json.dumps(doc['exit_status']))}</td></tr>",
        "</table>",
        *_outcomes_html(doc),
    ]
    if "strategies" in doc:
        st = doc["strategies"]
        parts.append(
            "<h2>By strategy</h2><p>"
            + ("The same seeds for every strategy (common random numbers)." if st["common_seeds"] else
               "The strategies flew different seeds: compare the rates with care.")
            + "</p><table><tr><th>strategy</th><th>runs</th><th>success</th><th>collisions</th>"
            "<th>window violations</th><th>min clearance [m]</th><th>height above the ground RMS error p50 [m]</th>"
            "<th>height above the clearance surface RMS error p50 [m]</th></tr>"
        )  # fmt: skip
        for name, e in st["by_value"].items():
            parts.append(
                f"<tr><td>{html.escape(name)}</td><td>{e['runs']}</td><td>{_pct(e['success'])}</td>"
                f"<td>{_pct(e['collisions'])}</td><td>{_pct(e['window_violations'])}</td>"
                f"<td>{_fmt(e['min_clearance_m'].get('min'))}</td><td>{_fmt(e['ground_rms_error_m'].get('p50'))}</td>"
                f"<td>{_fmt(e['agl_rms_error_m'].get('p50'))}</td></tr>"
            )
        parts.append("</table>")
    for name, f in doc["factors"].items():
        if "by_value" not in f:
            continue
        parts.append(
            f"<h3>By {html.escape(name)}</h3><table><tr><th>value</th><th>runs</th><th>success</th><th>collisions</th><th>min clearance [m]</th></tr>"
        )
        for v, e in f["by_value"].items():
            parts.append(
                f"<tr><td>{html.escape(v)}</td><td>{e['runs']}</td><td>{_pct(e['success'])}</td>"
                f"<td>{_pct(e['collisions'])}</td><td>{_fmt(e['min_clearance_m'].get('min'))}</td></tr>"
            )
        parts.append("</table>")
        if "smallest_value_without_collision" in f:
            parts.append(
                f"<p>Smallest {html.escape(name)} without a collision: {_fmt(f['smallest_value_without_collision'])}</p>"
            )
    for title, data in figs:
        parts.append(f"<h2>{html.escape(title)}</h2><img src='data:image/png;base64,{data}'>")
    for key, title in (("worst", "Worst runs"), ("failed_runs", "Runs that raised or timed out")):
        if not doc[key]:
            continue
        parts.append(
            f"<h2>{title}</h2><table><tr><th>run</th><th>seed</th><th>outcome</th><th>min clearance [m]</th><th>factors</th><th>replay</th></tr>"
        )
        for w in doc[key]:
            outcome = w["error"] or ("collision" if w["collision"] else w["exit_status"])
            facs = ", ".join(f"{k}={_fmt(v)}" for k, v in w["factors"].items())
            parts.append(
                f"<tr><td>{w['run_id']}</td><td>{w['seed']}</td><td>{html.escape(str(outcome))}</td>"
                f"<td>{_fmt(w['min_clearance_m'])}</td><td>{facs}</td><td><code>{html.escape(w['replay'])}</code></td></tr>"
            )
        parts.append("</table>")
    parts.append("</body></html>")
    return "\n".join(parts)


def write_summary(
    spec: CampaignSpec, runs: list[RunSpec], table: pa.Table, out: str | Path
) -> dict[str, Any]:
    """Write ``campaign.json``, ``report.html``, ``figures/*.png`` and the worst runs' replay missions."""
    out = Path(out)
    doc = summarize(spec, table, out)
    by_id = {r.run_id: r for r in runs}
    for w in doc["worst"] + doc["failed_runs"]:
        if w["run_id"] in by_id:
            write_replay(out, by_id[w["run_id"]])
    rows = table.to_pylist()
    factors = varied_factors(spec)
    figs = (
        campaign_figures(
            rows,
            factors,
            out,
            metrics=METRICS,
            factor_prefix=FACTOR_PREFIX,
            numeric={f for f in factors if factor_of(f).numeric},
            collision_rates=_collision_rates(rows, set(spec.grid_factors()) - {"seed"}),
        )
        if rows
        else []
    )
    atomic_write_text(out / "campaign.json", json.dumps(doc, indent=2, default=float) + "\n")
    atomic_write_text(out / "report.html", _html(doc, figs))
    return doc
