"""The ``terrainflight`` command line (typer).

Exit codes: 0 success, 2 bad input (one line naming the file, field or
waypoint, no traceback), 1 failure of the method (with a diagnosis).
Each command is a thin wrapper around a ``run_*`` function of the module that
owns the capability, so examples, tests and the CLI share one code path.
"""

from __future__ import annotations

import os
import sys
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, TextIO, TypeVar

import typer

from terrainflight import __version__
from terrainflight.errors import TerrainflightError

if TYPE_CHECKING:
    from rich.console import Console

app = typer.Typer(
    name="terrainflight",
    help="Terrain-following trajectory optimization, NMPC tracking and closed-loop simulation for multirotors.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

T = TypeVar("T")


def fail(message: str, code: int = 2) -> None:
    """Print one error line to stderr and exit with ``code``."""
    typer.echo(f"terrainflight: error: {message}", err=True)
    raise typer.Exit(code)


def guarded(fn: Callable[[], T]) -> T:
    """Run ``fn``; turn terrainflight errors into one line and an exit code."""
    try:
        return fn()
    except TerrainflightError as exc:
        fail(str(exc), exc.exit_code)
    except KeyboardInterrupt:
        fail("interrupted", 130)
    raise AssertionError("unreachable")  # pragma: no cover


def _version(value: bool) -> None:
    if value:
        typer.echo(f"terrainflight {__version__}")
        raise typer.Exit(0)


@app.callback()
def _root(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit.")
    ] = False,
) -> None:
    """terrainflight: plan, fly and report terrain-following missions."""


MissionArg = Annotated[Path, typer.Argument(help="Mission YAML file.", show_default=False)]


@app.command()
def check(mission: MissionArg) -> None:
    """Validate a mission file and print a summary of it."""
    from terrainflight.config import load_mission
    from terrainflight.planning.survey import survey_summary

    m = guarded(lambda: load_mission(mission))
    vp = m.vehicle_params()
    alt = m.altitude
    window = f"{alt.min_m}..{alt.max_m if alt.max_m is not None else 'inf'}"
    src = m.dem_path() or f"synthetic:{m.terrain.synthetic.kind}"  # type: ignore[union-attr]
    route = guarded(lambda: survey_summary(m, vp))  # before any output: a bad survey is one line
    from terrainflight.sim.authority import check_wind

    guarded(lambda: check_wind(vp, m.wind.mean_mps))  # the wind fly would refuse, refused here too
    typer.echo(f"{mission}: valid mission {m.name!r}")
    typer.echo(f"  terrain   {src}")
    wps = m.waypoints
    assert wps is not None  # generated from the survey when not given
    typer.echo(f"  waypoints {len(wps.points)} ({wps.crs})")
    for line in route:
        typer.echo(f"  {line}")
    typer.echo(f"  altitude  desired {alt.desired_m} m, window {window} m above terrain")
    typer.echo(f"  vehicle   {vp.name}, {vp.airframe.mass_kg} kg")


# --- plan command (owned by planner.py) ---
@app.command()
def plan(
    mission: MissionArg,
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder (created).", show_default=False)],
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress display, no summary.")] = False,
    as_json: Annotated[
        bool, typer.Option("--json", help="Print the plan summary as JSON on stdout.")
    ] = False,
) -> None:
    """Optimize a terrain-following trajectory: plan.json, trajectory.csv, terrain.npz and plots."""
    import json

    from terrainflight.config import load_mission
    from terrainflight.flight import run_plan
    from terrainflight.io.plan_files import PLAN_JSON, TRAJECTORY_CSV, plan_summary

    m = guarded(lambda: load_mission(mission))
    show = not quiet and not as_json and sys.stderr.isatty()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if show:
            from rich.console import Console
            from rich.live import Live
            from rich.text import Text

            console = Console(stderr=True)
            with Live(Text("planning: building the NLP ..."), console=console, transient=True) as live:

                def progress(it: int, obj: float, viol: float) -> None:
                    live.update(Text(f"planning: iteration {it:4d}  cost {obj:12.5g}  violation {viol:9.2e}"))

                result = guarded(lambda: run_plan(m, out, progress=progress))
        else:
            result = guarded(lambda: run_plan(m, out))
    for w in caught:
        if w.category.__module__.startswith("terrainflight"):
            typer.echo(f"terrainflight: warning: {w.message}", err=True)
    figures: list[Path] = []
    try:
        from terrainflight.io.report import plan_figures

        figures = plan_figures(out)
    except ImportError:  # pragma: no cover - report module absent
        pass
    except Exception as exc:  # plots must not fail a good plan
        typer.echo(f"terrainflight: warning: plots not written ({exc.__class__.__name__}: {exc})", err=True)
    if as_json:
        summary = plan_summary(result)
        summary.pop("mission", None)
        summary.pop("nodes_clearance_agl_m", None)
        summary["files"] = [str(p) for p in [out / PLAN_JSON, out / TRAJECTORY_CSV, *figures]]
        typer.echo(json.dumps(summary, indent=2))
    elif not quiet:
        s = result.solver
        typer.echo(
            f"plan {result.status}: {result.duration:.1f} s over {len(result.nodes_per_segment)} segment(s), "
            f"{s.name} {s.iterations} iterations, build {s.build_time_s:.2f} s, "
            f"solve {s.solve_time_s:.3f} s"
        )
        a = result.agl
        ground = (
            f"above the ground below {a.ground_min_m:.2f} .. {a.ground_max_m:.2f} m, "
            if a.ground_min_m is not None
            else ""
        )
        typer.echo(
            f"  height {ground}above {a.surface} {a.min_m:.2f} .. {a.max_m:.2f} m, "
            f"dense minimum {a.dense_min_m:.2f} m; waypoint errors "
            + ", ".join(f"{e:.2f}" for e in result.waypoint_errors_m)
            + " m"
        )
        typer.echo(
            f"  wrote {out / PLAN_JSON}, {out / TRAJECTORY_CSV}"
            + (f", {len(figures)} figures" if figures else "")
        )


PIPED_TABLE_WIDTH = 200
"""Columns of a result table printed to a pipe or file (rich's 80 squeeze the compare table)."""


def _table_console() -> Console:
    """The console result tables print to: the terminal's width, or :data:`PIPED_TABLE_WIDTH` off a terminal."""
    from rich.console import Console

    return Console() if sys.stdout.isatty() else Console(width=PIPED_TABLE_WIDTH)


# --- fly, demo and compare commands (terrainflight.flight.run, terrainflight.flight.compare) ---
SelfContainedOpt = Annotated[
    bool,
    typer.Option(
        "--self-contained",
        help="One report.html with plotly.js and the figures inside (to mail it); by default it "
        "links plotly.min.js and the PNGs beside it.",
    ),
]


def _flight_runner(quiet: bool, as_json: bool, run: Callable[..., T]) -> T:
    """Run a plan-and-fly job with a rich progress display on an interactive stderr."""
    show = not quiet and not as_json and sys.stderr.isatty()
    if not show:
        return guarded(lambda: run(progress=None, plan_progress=None))
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    console = Console(stderr=True)
    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
    )
    with Progress(*columns, console=console, transient=True) as bar:
        plan_task = bar.add_task("planning", total=None, info="building the NLP")
        fly_task = bar.add_task("flying", total=1.0, info="", visible=False)

        def plan_progress(it: int, obj: float, viol: float) -> None:
            bar.update(plan_task, info=f"iteration {it}  cost {obj:.4g}  violation {viol:.1e}")

        def progress(phase: str, t: float, total: float) -> None:
            if not bar.tasks[fly_task].visible:
                bar.update(plan_task, visible=False)
                bar.update(fly_task, visible=True, total=total)
            bar.update(fly_task, completed=min(t, total), info=f"{phase}  t = {t:5.1f} s")

        return guarded(lambda: run(progress=progress, plan_progress=plan_progress))


def _print_flight(result: object, out: Path, quiet: bool, as_json: bool) -> None:
    import json

    from terrainflight.flight import FlightResult
    from terrainflight.io.flight_files import summary_to_json

    assert isinstance(result, FlightResult)
    s = summary_to_json(result.summary)
    if as_json:
        typer.echo(json.dumps({**s, "files": [str(p) for p in result.files]}, indent=2, default=str))
        return
    if quiet:
        return
    from rich.table import Table

    def fmt(v: object, unit: str = "", digits: int = 3) -> str:
        return "-" if v is None else (f"{v:.{digits}f} {unit}".strip() if isinstance(v, float) else str(v))

    table = Table(title=f"flight {s['exit_status']}: {s.get('reason', '')}", show_header=False)
    plan = result.plan
    rows = [
        ("plan", f"{plan.status}, {plan.duration:.1f} s, solve {plan.solver.solve_time_s:.3f} s"),
        ("tracking RMS / max", f"{fmt(s['tracking']['rms_m'], 'm')} / {fmt(s['tracking']['max_m'], 'm')}"),
        (
            "height above the ground below min / max",
            f"{fmt(s['agl'].get('ground_min_m'), 'm', 2)} / {fmt(s['agl'].get('ground_max_m'), 'm', 2)}",
        ),
        (
            "height above clearance surface min / max",
            f"{fmt(s['agl']['min_m'], 'm', 2)} / {fmt(s['agl']['max_m'], 'm', 2)}",
        ),
        ("landing error", fmt(s.get("landing_error_m"), "m", 2)),
        (
            "MPC step p50 / p99",
            f"{fmt(s['mpc']['solve_time_ms']['p50'], 'ms', 2)} / "
            f"{fmt(s['mpc']['solve_time_ms']['p99'], 'ms', 2)}",
        ),
        ("MPC fallbacks", str(s["mpc"]["failures"])),
        ("EKF force RMS error", fmt(s["ekf"]["force_rms_error_n"], "N", 2)),
        ("real-time factor", fmt(s["sim"].get("real_time_factor"), "x", 1)),
    ]
    for key, val in rows:
        table.add_row(key, val)
    _table_console().print(table)
    report = out / "report.html"
    typer.echo(f"results in {out}" + (f"; report: {report}" if report.exists() else ""))


@app.command()
def fly(
    mission: MissionArg,
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder (created).", show_default=False)],
    plan_file: Annotated[
        Path | None,
        typer.Option("--plan", help="Fly this plan.json instead of planning.", show_default=False),
    ] = None,
    no_report: Annotated[bool, typer.Option("--no-report", help="Skip figures and report.html.")] = False,
    self_contained: SelfContainedOpt = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress display, no summary.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the flight summary as JSON.")] = False,
) -> None:
    """Plan (unless --plan is given) and fly a mission in the closed-loop simulation."""
    from terrainflight.config import load_mission
    from terrainflight.flight import run_fly

    m = guarded(lambda: load_mission(mission))
    result = _flight_runner(
        quiet,
        as_json,
        lambda **kw: run_fly(
            m, out, plan_path=plan_file, report=not no_report, self_contained=self_contained, **kw
        ),
    )
    _print_flight(result, out, quiet, as_json)
    if not result.ok:
        raise typer.Exit(1)


@app.command()
def demo(
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder (created).")] = Path("demo-output"),
    short: Annotated[bool, typer.Option("--short", help="Fly only the first 30 m (quick check).")] = False,
    self_contained: SelfContainedOpt = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress display, no summary.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the flight summary as JSON.")] = False,
) -> None:
    """Plan, fly and report the bundled demo mission (USGS Sagehen Creek, 4 m/s wind)."""
    from terrainflight.flight import run_demo

    result = _flight_runner(
        quiet, as_json, lambda **kw: run_demo(out, short=short, self_contained=self_contained, **kw)
    )
    _print_flight(result, out, quiet, as_json)
    if not result.ok:
        raise typer.Exit(1)


# --- compare command (owned by flight/compare.py) ---
@app.command()
def compare(
    mission: Annotated[
        Path | None, typer.Argument(help="Mission YAML file (or --demo).", show_default=False)
    ] = None,
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder (created).")] = Path(
        "compare-output"
    ),
    tolerance: Annotated[
        float,
        typer.Option("--tolerance", help="Thinning tolerance of terrainflight's own mission items [m]."),
    ] = 0.25,
    demo: Annotated[bool, typer.Option("--demo", help="Compare on the bundled demo mission.")] = False,
    self_contained: SelfContainedOpt = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress display, no table.")] = False,
) -> None:
    """Fly one mission, wind and seed several ways: QGroundControl's terrain-follow survey in
    AUTO.MISSION (tolerance 1, 3, 10 m on 30 m terrain; 3 m on the own DEM), terrainflight's
    plan as mission items, and the plan tracked by NMPC + EKF; write the table, plot and report."""
    from terrainflight.config import load_mission
    from terrainflight.flight import demo_mission
    from terrainflight.flight.compare import Comparison, run_compare

    if (mission is None) == (not demo):
        fail("compare: give a mission file or --demo (not both)")
    m = guarded(lambda: demo_mission() if mission is None else load_mission(mission))
    cmp = _flight_runner(
        quiet,
        False,
        lambda **kw: run_compare(m, out, tolerance_m=tolerance, self_contained=self_contained, **kw),
    )
    assert isinstance(cmp, Comparison)
    if not quiet:
        from rich.table import Table

        from terrainflight.io.compare_figures import COLUMNS, compare_rows

        table = Table(title=f"compare: {m.name}")
        for _, heading in COLUMNS:
            table.add_column(heading)
        for row in compare_rows(cmp.table)[1:]:
            table.add_row(
                *("-" if v is None else f"{v:.2f}" if isinstance(v, float) else str(v) for v in row)
            )
        _table_console().print(table)
        typer.echo(f"results in {out}; report: {out / 'report.html'}")


# --- report command (owned by io/report) ---
FolderArg = Annotated[
    Path, typer.Argument(help="Result folder (plan.json, trajectory.csv, ...).", show_default=False)
]


@app.command()
def report(folder: FolderArg, self_contained: SelfContainedOpt = False) -> None:
    """Write the figures (PNG) and report.html of a result folder, linking them and plotly.min.js beside it."""
    from terrainflight.io.report import build_report

    path = guarded(lambda: build_report(folder, self_contained=self_contained))
    typer.echo(f"report: {path}")


# --- export command (owned by export.py) ---
@app.command()
def export(
    folder: FolderArg,
    fmt: Annotated[
        str | None, typer.Option("--format", "-f", help="qgc, wpl, kml, geojson or csv.", show_default=False)
    ] = None,
    rate: Annotated[float, typer.Option("--rate", help="Sample rate of the csv export [Hz].")] = 10.0,
    tolerance: Annotated[float, typer.Option("--tolerance", help="3-D path thinning tolerance [m].")] = 0.25,
    source: Annotated[
        str, typer.Option("--source", help="What csv writes: plan or flight resampled, or the flight's log.")
    ] = "plan",
    out: Annotated[
        Path | None, typer.Option("--out", "-o", help="Output file [default: DIR/trajectory.<ext>].")
    ] = None,
) -> None:
    """Export a result folder for QGroundControl, MAVLink tools, Google Earth, GIS or a spreadsheet."""
    from terrainflight.io.export import FORMATS, run_export

    if fmt is None:
        fail(f"export: --format is required (one of {', '.join(FORMATS)})")
    res = guarded(
        lambda: run_export(folder, str(fmt), out=out, rate_hz=rate, tolerance_m=tolerance, source=source)
    )
    extra = f", max deviation {res.max_deviation_m:.3f} m" if res.max_deviation_m is not None else ""
    typer.echo(f"{res.format}: {res.path} ({res.points} points{extra})")


# --- identify command (owned by vehicles/sysid and io/identify.py) ---
@app.command()
def identify(
    log: Annotated[
        Path,
        typer.Argument(
            help="PX4 ULog (.ulg), CSV log (t, roll_cmd, ..., yaw) or a flight folder (flight.parquet)."
        ),
    ],
    out: Annotated[Path, typer.Option("--out", "-o", help="Vehicle parameter YAML to write.")],
    window: Annotated[
        str | None,
        typer.Option(help="Fitting window START:END (seconds since log start); default automatic."),
    ] = None,
    delay: Annotated[bool, typer.Option("--delay/--no-delay", help="Also fit a pure input delay.")] = False,
    preset: Annotated[
        str, typer.Option(help="Vehicle preset kept for unidentified axes (see --base).")
    ] = "friends-hexacopter",
    base: Annotated[
        str | None,
        typer.Option(
            help="Vehicle the models apply to: a preset name or a vehicle YAML file (airframe, limits; "
            "its values are kept for unidentified axes). Replaces --preset."
        ),
    ] = None,
    rate: Annotated[
        float | None, typer.Option(help="Resampling rate (Hz); default the attitude rate.")
    ] = None,
    plot: Annotated[Path | None, typer.Option(help="Plot PNG; default <out>_fit.png beside --out.")] = None,
    no_plot: Annotated[bool, typer.Option("--no-plot", help="Write no plot.")] = False,
    json_out: Annotated[bool, typer.Option("--json", help="Print the fit as JSON on stdout.")] = False,
) -> None:
    """Identify the attitude inner-loop models (Eq. 3 and 4) and the rotor drag from a flight log."""
    import json

    from terrainflight.io.identify import run_identify
    from terrainflight.vehicles import sysid as sysid

    def run() -> sysid.Identification:
        opts = sysid.IdentifyOptions(fit_delay=delay, rate_hz=rate)
        return run_identify(
            log, out, window=window, options=opts, preset=preset, plot=False if no_plot else plot, base=base
        )

    result = guarded(run)
    notes = [
        f"terrainflight: note: {line}" for line in (*result.kept_from_preset(), *result.validation_notes())
    ]
    if json_out:
        typer.echo(json.dumps(result.to_json(), indent=2))
        for line in notes:
            typer.echo(line, err=True)
        return
    typer.echo(f"{log}: identified ({result.status})")
    for line in result.summary_lines():
        typer.echo(line)
    for line in notes:
        typer.echo(line)
    typer.echo(f"wrote {out}")


# --- campaign command (owned by campaign/) ---
@app.command()
def campaign(
    campaign_file: Annotated[Path, typer.Argument(help="Campaign YAML file.", show_default=False)],
    out: Annotated[Path, typer.Option("--out", "-o", help="Campaign folder (created).", show_default=False)],
    scheduler: Annotated[
        str | None,
        typer.Option("--scheduler", help="Dask scheduler address (tcp://host:8786); default a LocalCluster."),
    ] = None,
    workers: Annotated[
        int | None,
        typer.Option("--workers", "-w", help="LocalCluster workers (default 2).", show_default=False),
    ] = None,
    resume: Annotated[
        bool, typer.Option("--resume", help="Run only the runs without a result in --out.")
    ] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress display, no summary.")] = False,
) -> None:
    """Run a Monte-Carlo campaign of seeded flights on Dask; results.parquet, campaign.json, report.html."""
    from terrainflight.campaign.runner import run_campaign
    from terrainflight.campaign.summary import summary_lines

    res = guarded(
        lambda: run_campaign(
            campaign_file,
            out,
            scheduler=scheduler,
            workers=workers,
            resume=resume,
            progress=False if quiet else None,
        )
    )
    if quiet:
        return
    s = res.summary

    def pct(r: dict) -> str:  # type: ignore[type-arg]
        lo, hi = r["ci95"]
        return f"{100 * (r['rate'] or 0):.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]"

    typer.echo(
        f"campaign {s.get('name')}: {s.get('runs')} runs ({res.ran} run now, {res.skipped} kept), "
        f"{res.wall_time_s:.0f} s"
    )
    if s:
        worst = s["metrics"]["min_clearance_m"].get("min")
        typer.echo(
            f"  success {pct(s['success'])}, collisions {s['collisions']['count']}, "
            f"window violations {s['window_violations']['count']}, errors {sum(s['errors'].values())}, "
            f"worst clearance {'-' if worst is None else f'{worst:.2f} m'}"
        )
        for line in summary_lines(s):
            typer.echo(line)
    typer.echo(f"  results in {out / 'results.parquet'}; report: {out / 'report.html'}")


# --- offboard and sitl commands (owned by link/) ---
@app.command()
def offboard(
    source: Annotated[
        Path, typer.Argument(help="Result folder (plan.json, trajectory.csv, terrain.npz) or its plan.json.")
    ],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder (created).", show_default=False)],
    connect: Annotated[
        str,
        typer.Option(
            "--connect",
            help="MAVLink connection as pymavlink takes it; on a companion e.g. udpin:0.0.0.0:14540 "
            "or /dev/ttyAMA0,921600.",
        ),
    ] = "udpin:127.0.0.1:14540",
    hover_thrust: Annotated[
        float | None,
        typer.Option(
            "--hover-thrust",
            help="Normalized hover thrust [default: read MPC_THR_HOVER].",
            show_default=False,
        ),
    ] = None,
    end: Annotated[str, typer.Option("--end", help="After the plan: land or hold.")] = "land",
    clock: Annotated[
        str, typer.Option("--clock", help="Control clock: wall, or vehicle (for `sitl --lockstep`).")
    ] = "wall",
    max_start_distance: Annotated[
        float, typer.Option("--max-start-distance", help="Largest distance vehicle to plan start [m].")
    ] = 5.0,
    max_tracking_error: Annotated[
        float, typer.Option("--max-tracking-error", help="Abort to hold above this tracking error [m].")
    ] = 3.0,
    telemetry_timeout: Annotated[
        float, typer.Option("--telemetry-timeout", help="Abort to hold when telemetry is older [s].")
    ] = 0.5,
    connect_timeout: Annotated[
        float, typer.Option("--connect-timeout", help="Wait this long for the vehicle's heartbeat [s].")
    ] = 30.0,
) -> None:
    """Fly a plan on a PX4 vehicle over MAVLink (companion computer, OFFBOARD attitude setpoints)."""
    from terrainflight.link.offboard import BridgeConfig, run_offboard

    if end not in ("land", "hold"):
        fail(f"--end: {end!r} is not one of land, hold")
    if clock not in ("wall", "vehicle"):
        fail(f"--clock: {clock!r} is not one of wall, vehicle")
    cfg = BridgeConfig(
        url=connect,
        hover_thrust=hover_thrust,
        end=end,  # type: ignore[arg-type]
        clock=clock,  # type: ignore[arg-type]
        max_start_distance_m=max_start_distance,
        max_tracking_error_m=max_tracking_error,
        telemetry_timeout_s=telemetry_timeout,
        connect_timeout_s=connect_timeout,
    )
    log, files = guarded(lambda: run_offboard(source, out, cfg))
    typer.echo(
        f"offboard flight {log.exit_status.value}: {log.reason}; wrote {', '.join(str(f) for f in files)}"
    )
    if log.exit_status.value != "complete":
        raise typer.Exit(1)


@app.command()
def sitl(
    mission: MissionArg,
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Output folder for the truth log (created).")
    ] = Path("sitl-output"),
    listen: Annotated[
        list[str] | None,
        typer.Option(
            "--listen",
            help="MAVLink link (repeat for more, like PX4's instances) [default: udpout:127.0.0.1:14540].",
            show_default=False,
        ),
    ] = None,
    speed: Annotated[
        float, typer.Option("--speed", help="Simulated seconds per wall second; 0 = as fast as possible.")
    ] = 1.0,
    lockstep: Annotated[
        bool, typer.Option("--lockstep", help="While setpoints stream, wait for each step's answer.")
    ] = False,
    timeout: Annotated[float, typer.Option("--timeout", help="End after this simulated time [s].")] = 600.0,
    start: Annotated[
        str | None,
        typer.Option(
            "--start",
            help="Where the vehicle stands, X,Y in local metres [default: first waypoint].",
            show_default=False,
        ),
    ] = None,
    exit_on_land: Annotated[
        bool, typer.Option("--exit-on-land", help="End 1 s after landing (default: stay up until stopped).")
    ] = False,
) -> None:
    """Run the simulator as a MAVLink vehicle with PX4's conventions (for `offboard`, MAVSDK, QGC)."""
    from terrainflight.config import load_mission
    from terrainflight.link.sitl import SitlConfig, run_sitl

    start_xy = None
    if start is not None:
        try:
            sx, sy = (float(v) for v in start.split(","))
        except ValueError:
            fail(f"--start: {start!r} is not X,Y in metres")
        start_xy = (sx, sy)
    if speed < 0:
        fail("--speed: must be >= 0")
    m = guarded(lambda: load_mission(mission))
    cfg = SitlConfig(
        urls=list(listen) if listen else ["udpout:127.0.0.1:14540"],
        speed=speed,
        lockstep=lockstep,
        timeout_s=timeout,
        start_xy=start_xy,
        exit_on_land=exit_on_land,
    )
    log, files = guarded(lambda: run_sitl(m, out, cfg))
    typer.echo(f"sitl {log.exit_status.value}: {log.reason}; wrote {', '.join(str(f) for f in files)}")
    if log.exit_status.value not in ("complete", "timeout"):
        raise typer.Exit(1)


def _show_warning(
    message: Warning | str,
    category: type[Warning],
    filename: str,
    lineno: int,
    file: TextIO | None = None,
    line: str | None = None,
) -> None:
    """terrainflight's own warnings as one ``terrainflight: warning:`` line; others as Python prints them."""
    if category.__module__.startswith("terrainflight"):
        typer.echo(f"terrainflight: warning: {message}", err=True)
    else:
        _PYTHON_SHOWWARNING(message, category, filename, lineno, file, line)


_PYTHON_SHOWWARNING = warnings.showwarning


def main() -> None:
    """Entry point of the console script.

    A warning of terrainflight's (wind, endurance, soft h+, dense check) is printed as one
    line, the way errors are, instead of Python's file, line and category. An exception
    that is neither bad input nor a diagnosed failure of the method is a defect: it too
    ends in one line and exit code 1; ``TERRAINFLIGHT_DEBUG=1`` shows its traceback.
    """
    warnings.showwarning = _show_warning
    try:
        app(prog_name="terrainflight")
    except Exception as exc:  # a defect, not bad input: one line and exit 1, the traceback on request
        if os.environ.get("TERRAINFLIGHT_DEBUG"):
            raise
        detail = " ".join(str(exc).split())[:300]
        typer.echo(
            f"terrainflight: error: internal error ({type(exc).__name__}: {detail}); "
            "set TERRAINFLIGHT_DEBUG=1 for the traceback",
            err=True,
        )
        sys.exit(1)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
