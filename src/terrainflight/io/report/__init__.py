"""Figures and an offline HTML report of a result folder.

Everything here only *reads* result files (``plan.json``, ``trajectory.csv``,
``terrain.npz``, ``flight.json``, ``flight.parquet`` or an older ``flight.csv``; see
ARCHITECTURE.md) through :func:`terrainflight.io.results.load_results`; numerical
modules never import this package, so matplotlib stays out of planning and flying.

* :func:`plan_figures` (:mod:`.plan`) -- 3-D path over the terrain, top-down
  map with the waypoints and their tolerance circles, height above terrain with the
  h-/h+ band, speeds / thrust / attitude / acceleration against their limits.
* :func:`flight_figures` (:mod:`.flight`) -- 3-D and top-down flown path with
  the plan, height above terrain with the phases shaded, tracking error, MPC solve
  times, estimated against true external force. Returns ``[]`` for a plan-only folder.
* :func:`build_report` (:mod:`.html`) -- both, plus ``report.html``: the PNGs, the
  summary figures of ``plan.json`` / ``flight.json``, the mission settings and an
  interactive plotly 3-D view. By default it links the PNGs and ``plotly.min.js``
  (written beside it) and works offline from its folder; ``self_contained=True``
  inlines both, so the one file works anywhere.

What the plan's and the flight's figures share is in :mod:`.figures`.
"""

from terrainflight.io.report.flight import flight_figures
from terrainflight.io.report.html import REPORT_HTML, build_report, flatten_summary
from terrainflight.io.report.plan import plan_figures

__all__ = ["REPORT_HTML", "build_report", "flatten_summary", "flight_figures", "plan_figures"]
