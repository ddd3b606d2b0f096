"""The flight's files, owned by ``io.flight_files``: typed ``flight.json``, the Parquet log,
the older CSV log, the CSV export, and a report whose size does not grow with the flight."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from plotly.offline import get_plotlyjs
from typer.testing import CliRunner

from resultdata import SHORT_RUN, make_result_folder, short_run, short_run_result
from terrainflight.app.cli import app
from terrainflight.errors import InputError
from terrainflight.flight.summary import summary_options
from terrainflight.io.export import run_export
from terrainflight.io.flight_files import (
    FLIGHT_CSV,
    FLIGHT_PARQUET,
    LENGTH_UNIT,
    PARQUET_ZSTD_LEVEL,
    SHORT_SIGNIFICAND_BITS,
    EkfSummary,
    FlightSummary,
    PhaseSummary,
    TrackingSummary,
    read_flight_log,
    round_significand,
    summary_from_json,
    summary_to_json,
    write_flight_json,
    write_flight_log,
)
from terrainflight.io.report import build_report
from terrainflight.io.report.html import VIEW_MAX_POINTS, _plotly_view, view_indices
from terrainflight.io.results import load_results, read_csv_columns
from terrainflight.sim.log import LOG_COLUMNS, FlightLog

LEGACY = Path(__file__).resolve().parent / "data" / "legacy_result"

pytestmark = SHORT_RUN


@pytest.fixture
def legacy(tmp_path: Path) -> Path:
    out = tmp_path / "legacy"
    shutil.copytree(LEGACY, out)
    return out


# --------------------------------------------------------------------------- #
# typed flight.json
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("which", ["legacy", "short"])
def test_flight_json_reads_into_typed_summaries_and_writes_back_the_same_keys(
    which: str, legacy: Path, tmp_path: Path
) -> None:
    folder = legacy if which == "legacy" else short_run()
    raw = json.loads((folder / "flight.json").read_text())
    s = summary_from_json(raw)
    assert isinstance(s.tracking, TrackingSummary) and isinstance(s.ekf, EkfSummary)
    assert all(isinstance(p, PhaseSummary) for p in s.phases)
    assert s.tracking.max_m == raw["tracking"]["max_m"] and s.mpc.failures == raw["mpc"]["failures"]
    assert s.ekf.phases == ("handover", "follow")  # the mission's EKF window, a key only it writes
    assert s.extra["plan"] == raw["plan"] and "landing_error_m" in s.extra
    # one reader, one writer: write -> read gives the same object, the same keys in the same order
    assert summary_to_json(s) == raw and list(summary_to_json(s)) == list(raw)
    path = write_flight_json(tmp_path / "flight.json", s)
    assert summary_from_json(json.loads(path.read_text())) == s
    assert load_results(folder).flight_summary == s


def _flat(values: tuple) -> list:
    """The numbers of a nested tuple (a summary's fields), in order."""
    return [w for v in values for w in (_flat(v) if isinstance(v, tuple) else [v])]


def test_a_flight_summary_round_trips_from_the_log(tmp_path: Path) -> None:
    """The summary computed from a real log (not read from a file) survives write -> read unchanged."""
    made = make_result_folder(tmp_path / "f")
    folder, mission = made.path, made.mission
    log = FlightLog.read(folder)
    s = log.summarize(**summary_options(mission))
    assert isinstance(s, FlightSummary) and s.ekf.phases is None and "phases" not in summary_to_json(s)["ekf"]
    back = summary_from_json(json.loads(write_flight_json(tmp_path / "flight.json", s).read_text()))
    assert back == s
    assert summary_to_json(log.summarize(**summary_options(mission))) == summary_to_json(s)
    # the figures the mission did not change equal those in the folder's flight.json (computed
    # in float64 during the flight), to the log's float32: 0.12 mm on the demo's 2 km elevations
    stored = summary_from_json(json.loads((folder / "flight.json").read_text()))
    for mine, theirs in zip(
        (s.tracking, s.agl, s.mpc, s.rotors),
        (stored.tracking, stored.agl, stored.mpc, stored.rotors),
        strict=True,
    ):
        assert _flat(dataclasses.astuple(mine)) == pytest.approx(
            _flat(dataclasses.astuple(theirs)), rel=1e-6, abs=2.5e-4
        ), mine


def test_a_malformed_flight_json_names_the_file_and_the_key() -> None:
    with pytest.raises(InputError, match="exit_status"):
        summary_from_json({"tracking": {}})
    with pytest.raises(InputError, match=r"flight\.json\.tracking"):
        summary_from_json({"exit_status": "complete", "tracking": [1, 2]})
    with pytest.raises(InputError, match=r"flight\.json\.phases\[0\]"):
        summary_from_json({"exit_status": "complete", "phases": [{"name": "a", "bogus": 1}]})


# --------------------------------------------------------------------------- #
# the log: Parquet, the older CSV, the CSV export
# --------------------------------------------------------------------------- #
def test_parquet_log_has_the_columns_of_the_csv_and_its_values_to_its_digits(tmp_path: Path) -> None:
    folder = make_result_folder(tmp_path / "f").path
    assert (folder / FLIGHT_PARQUET).is_file() and not (folder / FLIGHT_CSV).exists()
    log = FlightLog.read(folder)
    pq_cols = read_flight_log(folder / FLIGHT_PARQUET)
    assert list(pq_cols) == log.columns and list(pq_cols)[:3] == ["t", "phase", "mode"]
    out = run_export(folder, "csv", source="log").path
    assert out == folder / FLIGHT_CSV
    header = out.read_text().splitlines()[0]
    assert header == ",".join(log.columns)
    csv_cols = read_csv_columns(out)  # the generic CSV reader, independent of the log's
    assert list(csv_cols) == list(pq_cols)
    assert len(csv_cols["t"]) == len(pq_cols["t"]) == len(log) > 1000
    for name, v in pq_cols.items():
        if v.dtype == object:
            assert list(csv_cols[name]) == list(v), name
        else:  # the CSV's ten significant digits, NaN as an empty cell
            np.testing.assert_allclose(csv_cols[name], v, rtol=1e-9, atol=0, err_msg=name)
            assert np.array_equal(np.isnan(csv_cols[name]), np.isnan(v)), name
    assert log.phase == list(pq_cols["phase"])


def test_parquet_log_keeps_the_time_exact_and_every_other_number_to_float32(tmp_path: Path) -> None:
    """Written from a real run's columns in float64: ``t`` comes back bit for bit, every other
    number as its float32 rounding (NaN kept), in fewer bytes than the float64 table."""
    folder = make_result_folder(tmp_path / "f").path
    cols = read_flight_log(folder / FLIGHT_PARQUET)
    rng = np.random.default_rng(7)
    # sensor-like low bits on every number, as the simulator's float64 state carries
    exact = {n: v if v.dtype == object else v + 1e-9 * rng.standard_normal(len(v)) for n, v in cols.items()}
    path = write_flight_log(tmp_path / "again.parquet", exact)
    back = read_flight_log(path)
    assert list(back) == list(exact)
    np.testing.assert_array_equal(back["t"], exact["t"])
    for name, v in exact.items():
        if v.dtype == object:
            assert list(back[name]) == list(v), name
        elif name != "t":
            assert back[name].dtype == np.float64, name
            np.testing.assert_array_equal(back[name], v.astype(np.float32).astype(np.float64), err_msg=name)
    wide = pa.table({n: pa.array(list(v)) if v.dtype == object else pa.array(v) for n, v in exact.items()})
    floats = [n for n, v in exact.items() if v.dtype != object]
    pq.write_table(
        wide,
        tmp_path / "f64.parquet",
        compression="zstd",
        compression_level=PARQUET_ZSTD_LEVEL,
        use_byte_stream_split=floats,
    )
    assert path.stat().st_size < 0.6 * (tmp_path / "f64.parquet").stat().st_size


def test_the_csv_export_of_an_older_folder_is_its_flight_csv_byte_for_byte(
    legacy: Path, tmp_path: Path
) -> None:
    old = (legacy / FLIGHT_CSV).read_text()
    out = tmp_path / "log.csv"
    r = CliRunner().invoke(
        app, ["export", str(legacy), "--format", "csv", "--source", "log", "--out", str(out)]
    )
    assert r.exit_code == 0, r.output
    assert out.read_text() == old
    # and the same once the log went through Parquet (FlightLog reads the CSV, writes Parquet)
    log = FlightLog.read(legacy)
    again = tmp_path / "again"
    shutil.copytree(legacy, again)
    (again / FLIGHT_CSV).unlink()
    log.write(again, summary=summary_from_json(json.loads((legacy / "flight.json").read_text())))
    assert load_results(again).flight == json.loads((legacy / "flight.json").read_text())
    out2 = run_export(again, "csv", source="log", out=tmp_path / "log2.csv").path
    # the Parquet log keeps t exactly, lengths to float32 (half a unit in the 24th bit), the
    # other numbers to 19 significant bits
    assert out2.read_text().splitlines()[0] == old.splitlines()[0]
    cols_old, cols_new = read_csv_columns(legacy / FLIGHT_CSV), read_csv_columns(out2)
    units = {name: unit for name, unit, _ in LOG_COLUMNS}
    for name, v in cols_old.items():
        if v.dtype == object:
            assert list(cols_new[name]) == list(v), name
        else:
            bits = 24 if units.get(name, LENGTH_UNIT) == LENGTH_UNIT else SHORT_SIGNIFICAND_BITS
            rtol = 0 if name == "t" else 2.0**-bits + 2.0**-24 + 1e-9  # float32, then the bits
            np.testing.assert_allclose(cols_new[name], v, rtol=rtol, atol=0, err_msg=name)


def test_round_significand_keeps_the_stated_bits_and_every_special_value() -> None:
    rng = np.random.default_rng(11)
    v = (rng.standard_normal(100_000) * 10.0 ** rng.uniform(-30, 30, 100_000)).astype(np.float32)
    r = round_significand(v, SHORT_SIGNIFICAND_BITS)
    err = np.abs(r.astype(np.float64) - v) / np.abs(v.astype(np.float64))
    assert err.max() <= 2.0**-SHORT_SIGNIFICAND_BITS
    assert err.max() > 0.9 * 2.0**-SHORT_SIGNIFICAND_BITS  # the bits are really dropped
    assert np.array_equal(np.sign(r), np.sign(v))
    low = r.view(np.uint32) & np.uint32((1 << (24 - SHORT_SIGNIFICAND_BITS)) - 1)
    assert not low.any()  # zero low bits: what zstd then compresses
    big = np.float32(np.finfo(np.float32).max)
    special = np.array([np.nan, np.inf, -np.inf, 0.0, -0.0, big, -big, 1.5], dtype=np.float32)
    out = round_significand(special, SHORT_SIGNIFICAND_BITS)
    assert np.isnan(out[0]) and list(out[1:]) == list(special[1:])
    assert np.array_equal(round_significand(v, 24), v)


def test_parquet_log_rounds_what_is_not_a_length_and_gets_smaller(tmp_path: Path) -> None:
    """A real run's log (in memory, float64) written with its units: lengths and ``t`` as
    before, the other numbers to 19 significant bits, the file at least 5 % smaller than with
    all 24 bits."""
    log = short_run_result().log  # type: ignore[attr-defined]
    noisy = {n: np.asarray(v) for n, v in log.log_columns.items()}
    units = {name: unit for name, unit, _ in LOG_COLUMNS}
    rounded = read_flight_log(write_flight_log(tmp_path / "r.parquet", noisy, units))
    full = write_flight_log(tmp_path / "full.parquet", noisy)  # no units: nothing rounded
    shortened = 0
    for name, v in noisy.items():
        if v.dtype.kind not in "fiub":  # phase, mode
            continue
        single = v.astype(np.float32).astype(np.float64)
        if name == "t":
            np.testing.assert_array_equal(rounded[name], v)
        elif units.get(name, LENGTH_UNIT) == LENGTH_UNIT:
            np.testing.assert_array_equal(rounded[name], single, err_msg=name)
        else:
            np.testing.assert_allclose(rounded[name], single, rtol=2.0**-SHORT_SIGNIFICAND_BITS, atol=0)
            shortened += int(not np.array_equal(rounded[name], single))
    assert shortened >= 20
    assert (tmp_path / "r.parquet").stat().st_size < 0.95 * full.stat().st_size


def test_a_folder_with_a_log_but_no_flight_json_is_refused(tmp_path: Path) -> None:
    folder = make_result_folder(tmp_path / "f").path
    (folder / "flight.json").unlink()
    with pytest.raises(InputError, match=r"flight\.json not found"):
        load_results(folder)
    folder = make_result_folder(tmp_path / "g").path
    (folder / FLIGHT_PARQUET).unlink()
    with pytest.raises(InputError, match=r"flight\.parquet or flight\.csv not found"):
        load_results(folder)
    (folder / FLIGHT_PARQUET).write_bytes(b"not parquet")
    with pytest.raises(InputError, match=r"flight\.parquet: cannot read"):
        load_results(folder)


# --------------------------------------------------------------------------- #
# the report's 3-D view does not grow with the flight
# --------------------------------------------------------------------------- #
def test_view_indices_are_even_with_both_ends() -> None:
    assert np.array_equal(view_indices(10), np.arange(10))
    k = view_indices(330_000)
    assert len(k) <= VIEW_MAX_POINTS and k[0] == 0 and k[-1] == 329_999
    gaps = np.diff(k)
    assert gaps.min() >= 65 and gaps.max() <= 67


def _lengthened(folder: Path, times: int) -> None:
    """Replace the folder's log and trajectory by the real ones flown ``times`` times in a row.

    The test's own shape (no run gives a 110-minute survey in a test): each copy shifted
    in time and 30 m east, every row kept.
    """
    cols = read_flight_log(folder / FLIGHT_PARQUET)
    n, span = len(cols["t"]), float(cols["t"][-1] - cols["t"][0]) + 0.02
    long = {}
    for name, v in cols.items():
        reps = [v] * times
        if name == "t":
            reps = [v + i * span for i in range(times)]
        elif name in ("x", "x_est", "x_ref"):
            reps = [v + 30.0 * i for i in range(times)]
        long[name] = np.concatenate(reps)
    write_flight_log(folder / FLIGHT_PARQUET, long)
    assert len(read_flight_log(folder / FLIGHT_PARQUET)["t"]) == n * times
    tr = read_csv_columns(folder / "trajectory.csv")
    tspan = float(tr["t"][-1] - tr["t"][0]) + 0.1
    rows = []
    for i in range(times):
        shifted = {k: v + (i * tspan if k == "t" else 30.0 * i if k == "x" else 0.0) for k, v in tr.items()}
        rows.extend(zip(*shifted.values(), strict=True))
    lines = [",".join(tr), *(",".join(f"{v:.10g}" for v in r) for r in rows)]
    (folder / "trajectory.csv").write_text("\n".join(lines) + "\n")


def test_a_long_flights_3d_view_and_report_are_no_bigger_than_a_short_ones(tmp_path: Path) -> None:
    short = make_result_folder(tmp_path / "short").path
    long = make_result_folder(tmp_path / "long").path
    times = 140  # the short run's ~2 400 rows 140 times: the 110-minute survey's ~330 000 rows at 50 Hz
    _lengthened(long, times)
    res_s, res_l = load_results(short), load_results(long)
    assert len(res_l.flight_log["t"]) == times * len(res_s.flight_log["t"]) > 300_000
    data_s, data_l = len(_plotly_view(res_s)), len(_plotly_view(res_l))  # without plotly.js
    assert 0 < data_l <= 2_000_000, data_l  # the view's own data: paths, terrain, layout
    assert data_l <= data_s + 500_000, (data_s, data_l)
    size_s = build_report(short).stat().st_size
    size_l = build_report(long).stat().st_size
    assert size_l - size_s <= 1_000_000, (size_s, size_l)  # the view is decimated
    assert size_l <= 2_000_000, size_l  # plotly.js and the PNGs lie beside it
    # self-contained, the long flight's page weighs plotly.js and its figures more, no more
    inline_s = build_report(short, self_contained=True).stat().st_size
    inline_l = build_report(long, self_contained=True).stat().st_size
    assert inline_l - inline_s <= 1_000_000, (inline_s, inline_l)  # the figures are PNGs
    assert inline_l - size_l >= len(get_plotlyjs()), (size_l, inline_l)
    # nothing lost in the files: the log keeps every row
    assert len(load_results(long).flight_log["t"]) == times * len(res_s.flight_log["t"])


def test_frozen_summaries() -> None:
    s = FlightSummary(exit_status="complete")
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.reason = "x"  # type: ignore[misc]
