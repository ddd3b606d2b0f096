"""The campaign's results on disk: one Parquet part per finished run, and the table they make.

Layout of a campaign folder ``DIR``:

- ``campaign_spec.json`` -- the campaign's fingerprint and expansion (what ``--resume`` checks);
- ``plans/<key>/plan.json``, ``trajectory.csv`` -- each plan, computed once;
- ``results/parts/<run_id>.parquet`` -- one row per finished run, written
  atomically as the run finishes (a killed campaign loses no finished run,
  and a part is never half-written);
- ``results.parquet`` -- all parts in run order, written at the end;
- ``campaign.json``, ``report.html``, ``figures/``, ``replay/`` -- the summary.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from terrainflight._util.files import atomic_write
from terrainflight.campaign.spec import CampaignSpec, RunSpec, factor_of

FACTOR_PREFIX = "f_"
"""Factor columns are ``f_<factor name>``."""

BASE_FIELDS: list[tuple[str, pa.DataType]] = [
    ("run_id", pa.string()),
    ("index", pa.int64()),
    ("mission", pa.string()),
    ("seed", pa.int64()),
    ("plan_key", pa.string()),
    ("attempts", pa.int64()),
    ("status", pa.string()),
    ("error", pa.string()),
    ("first_error", pa.string()),
    ("exit_status", pa.string()),
    ("reason", pa.string()),
    ("success", pa.bool_()),
    ("collision", pa.bool_()),
    ("window_violation", pa.bool_()),
    ("min_height_above_terrain_m", pa.float64()),
    ("min_clearance_m", pa.float64()),
    ("h_min_m", pa.float64()),
    ("tracking_rms_m", pa.float64()),
    ("tracking_max_m", pa.float64()),
    ("landing_error_m", pa.float64()),
    ("agl_rms_error_m", pa.float64()),
    ("ground_rms_error_m", pa.float64()),
    ("mpc_failures", pa.int64()),
    ("sim_time_s", pa.float64()),
    ("plan_duration_s", pa.float64()),
    ("plan_min_m", pa.float64()),
    ("outcome", pa.string()),
    ("fault_time_s", pa.float64()),
    ("fault_detected", pa.bool_()),
    ("time_to_detect_s", pa.float64()),
    ("min_height_after_fault_m", pa.float64()),
    ("qp_failures", pa.int64()),
    ("ekf_rejections", pa.int64()),
    ("ekf_inflations", pa.int64()),
    ("ekf_reinits", pa.int64()),
]
"""The columns every campaign has (factor and timing columns follow). A part written before the
fault, tracker and ground-height columns existed reads back with them null (:meth:`ResultStore.table`)."""
TIMING_FIELDS: list[tuple[str, pa.DataType]] = [
    ("wall_time_s", pa.float64()),
    ("setup_time_s", pa.float64()),
    ("real_time_factor", pa.float64()),
    ("worker", pa.string()),
]
"""Columns that depend on the machine and the moment (left out when comparing results)."""


def schema(spec: CampaignSpec) -> pa.Schema:
    """The result table's schema: fixed columns, one column per factor, timing columns."""
    fields = [pa.field(n, t) for n, t in BASE_FIELDS]
    for name in sorted(spec.factors):
        if name == "seed":
            continue
        f = factor_of(name)
        kind = pa.float64() if f.numeric and not f.extra else pa.string()
        fields.append(pa.field(FACTOR_PREFIX + name, kind))
    fields += [pa.field(n, t) for n, t in TIMING_FIELDS]
    return pa.schema(fields)


def deterministic_columns(table: pa.Table) -> list[str]:
    """The columns a reproducible campaign must reproduce exactly (all but the timing ones)."""
    timing = {n for n, _ in TIMING_FIELDS}
    return [c for c in table.column_names if c not in timing]


def row_for(
    run: RunSpec, result: Mapping[str, Any], attempts: int, first_error: str | None, sch: pa.Schema
) -> dict[str, Any]:
    """One table row: the run's identity and factors plus its result."""
    row: dict[str, Any] = {name: None for name in sch.names}
    row.update({k: v for k, v in result.items() if k in row})
    row.update(
        run_id=run.run_id,
        index=run.index,
        mission=run.mission_name,
        seed=run.seed,
        plan_key=run.plan_key,
        attempts=attempts,
        first_error=first_error,
    )
    for name, value in run.values.items():
        col = FACTOR_PREFIX + name
        if col in row:
            row[col] = value if sch.field(col).type == pa.float64() else str(value)
    return row


class ResultStore:
    """The part files of a campaign folder."""

    def __init__(self, out: str | Path, sch: pa.Schema) -> None:
        self.out = Path(out)
        self.parts = self.out / "results" / "parts"
        self.schema = sch

    def write(self, row: Mapping[str, Any]) -> Path:
        """Write one finished run as its own part, atomically."""
        table = pa.Table.from_pylist([dict(row)], schema=self.schema)
        path = self.parts / f"{row['run_id']}.parquet"
        return atomic_write(path, lambda fh: pq.write_table(table, fh), binary=True)

    def done(self) -> set[str]:
        """Run ids that have a part (finished, with or without an error)."""
        if not self.parts.is_dir():
            return set()
        return {p.stem for p in self.parts.glob("r*.parquet")}

    def table(self) -> pa.Table:
        """All parts as one table in run order (empty table with the schema if none)."""
        paths = sorted(self.parts.glob("r*.parquet")) if self.parts.is_dir() else []
        tables = [pq.read_table(p, schema=self.schema) for p in paths]
        if not tables:
            return self.schema.empty_table()
        t = pa.concat_tables(tables)
        return t.sort_by([("index", "ascending")])

    def write_table(self, table: pa.Table | None = None) -> Path:
        """Write ``results.parquet`` (all parts) atomically."""
        t = self.table() if table is None else table
        return atomic_write(self.out / "results.parquet", lambda fh: pq.write_table(t, fh), binary=True)


def rows(table: pa.Table) -> Iterable[dict[str, Any]]:
    """The table as dicts, one per run."""
    return table.to_pylist()
