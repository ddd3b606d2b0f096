"""Build a realistic result folder for the report and export tests, without the planner or simulator.

The folder follows the file contracts of ARCHITECTURE.md: ``plan.json``,
``trajectory.csv`` and ``terrain.npz`` (what ``terrainflight plan`` writes)
and, optionally, ``flight.json`` and ``flight.csv`` (what ``fly`` adds).

The terrain is the bundled Sagehen DEM crop in a local frame centred on the
crop; the "plan" is a smooth spline through the demo mission's waypoints held
3 m above a footprint-dilated clearance surface; the "flight" is that plan
with seeded tracking errors, a take-off and a landing phase, wind forces and
an estimator that lags them. Every summary figure in the JSON files is
computed from the CSV columns written beside it.
"""

from __future__ import annotations

import csv
import itertools
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rasterio
from pyproj import Transformer
from scipy.interpolate import CubicSpline, RectBivariateSpline

from terrainflight.config import load_mission
from terrainflight.data import demo_mission_path

TRAJECTORY_COLUMNS = (
    "t,x,y,z,vx,vy,vz,roll,pitch,yaw,thrust,roll_cmd,pitch_cmd,yaw_cmd,ax,ay,az,terrain_z,agl".split(",")
)
FLIGHT_COLUMNS = (
    "t,phase,x,y,z,vx,vy,vz,roll,pitch,yaw,x_est,y_est,z_est,x_ref,y_ref,z_ref,"
    "thrust_cmd,roll_cmd,pitch_cmd,yaw_cmd,fx_est,fy_est,fz_est,fx_true,fy_true,fz_true,"
    "terrain_z,clearance_z,agl,airborne,solve_time_ms,controller_ok"
).split(",")
G = 9.80665
H_DES = 3.0


class Surface:
    """Interpolating bicubic spline of a grid, as the planner fits it; called with points (n, 2) as (y, x)."""

    def __init__(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> None:
        self._f = RectBivariateSpline(y, x, z, kx=3, ky=3, s=0)

    def __call__(self, yx: np.ndarray) -> np.ndarray:
        yx = np.atleast_2d(np.asarray(yx, dtype=float))
        return np.asarray(self._f.ev(yx[:, 0], yx[:, 1]), dtype=float)


@dataclass
class Folder:
    """Paths and the arrays the folder was built from (for assertions)."""

    path: Path
    crs: str
    origin: tuple[float, float]
    waypoints_lonlat: np.ndarray
    waypoints_local: np.ndarray
    terrain: Surface
    clearance: Surface
    bounds_lonlat: tuple[float, float, float, float]


def _write_csv(path: Path, names: list[str], cols: dict[str, np.ndarray]) -> None:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(names)
        for row in zip(*(cols[n] for n in names), strict=True):
            w.writerow([v if isinstance(v, str) else f"{v:.12g}" for v in row])


def _terrain_grid() -> tuple[str, tuple[float, float], np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    m = load_mission(demo_mission_path())
    with rasterio.open(m.dem_path()) as ds:
        z = ds.read(1).astype(float)[::-1]  # rows south to north
        crs = ds.crs.to_string()
        b = ds.bounds
        res = ds.res[0]
    ox, oy = (b.left + b.right) / 2, (b.bottom + b.top) / 2
    x = b.left + res / 2 + res * np.arange(z.shape[1]) - ox
    y = b.bottom + res / 2 + res * np.arange(z.shape[0]) - oy
    # footprint clearance: the highest terrain within r = 0.95 m, to first order z + r |grad z|
    gy_, gx_ = np.gradient(z, res)
    clearance = z + 0.95 * np.hypot(gx_, gy_)
    return crs, (ox, oy), x, y, z, clearance


def _smooth_path(wps: np.ndarray, speed: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Positions (n, 2) and times (n,) along a spline through the waypoints at a smooth speed profile."""
    chord = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(wps, axis=0), axis=1))]
    sp = CubicSpline(chord, wps, bc_type="natural")
    s_fine = np.linspace(0, chord[-1], 4000)
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(sp(s_fine), axis=0), axis=1))]
    length = arc[-1]
    ramp = 5.0  # s to reach cruise speed
    T = length / speed + ramp
    t = np.arange(0.0, T + 1e-9, dt)
    # speed profile: smooth ramp up and down, integral = length
    v = speed * np.clip(np.minimum(t, T - t) / ramp, 0, 1)
    v = 0.5 * (1 - np.cos(np.pi * v / speed)) * speed
    s = np.r_[0.0, np.cumsum(0.5 * (v[1:] + v[:-1]) * dt)]
    s *= length / s[-1]
    xy = sp(np.interp(s, arc, s_fine))
    return xy, t


def make_result_folder(path: Path, with_flight: bool = True, seed: int = 0) -> Folder:
    """Write a plan (and optionally a flight) result folder into ``path``."""
    rng = np.random.default_rng(seed)
    path.mkdir(parents=True, exist_ok=True)
    mission = load_mission(demo_mission_path())
    crs, (ox, oy), gx, gy, gz, gcl = _terrain_grid()
    np.savez(path / "terrain.npz", x=gx, y=gy, z=gz, clearance_z=gcl)
    terrain = Surface(gx, gy, gz)
    clearance = Surface(gx, gy, gcl)

    to_crs = Transformer.from_crs("EPSG:4326", crs, always_xy=True)
    to_ll = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
    wps_ll = np.asarray(mission.waypoints.points, dtype=float)
    ex, ny = to_crs.transform(wps_ll[:, 0], wps_ll[:, 1])
    wps = np.stack([np.asarray(ex) - ox, np.asarray(ny) - oy], axis=1)

    # ---- plan ------------------------------------------------------------
    dt = 0.2
    xy, t = _smooth_path(wps, speed=0.9, dt=dt)
    ground = terrain(np.stack([xy[:, 1], xy[:, 0]], axis=1))
    clear = clearance(np.stack([xy[:, 1], xy[:, 0]], axis=1))
    wobble = 0.15 * np.sin(2 * np.pi * t / 23.0)
    z_raw = clear + H_DES + wobble
    # smooth the altitude a little, as a planner with an acceleration cost would
    k = np.ones(9) / 9
    z = np.convolve(np.pad(z_raw, 4, mode="edge"), k, mode="valid")
    z = np.maximum(z, clear + 2.55)
    vx, vy, vz = (np.gradient(c, t) for c in (xy[:, 0], xy[:, 1], z))
    ax, ay, az = (np.gradient(c, t) for c in (vx, vy, vz))
    yaw = np.unwrap(np.arctan2(np.gradient(xy[:, 1]), np.gradient(xy[:, 0])))
    yaw = np.angle(np.exp(1j * yaw))
    c, s_ = np.cos(yaw), np.sin(yaw)
    pitch = np.arctan2(ax * c + ay * s_, G + az)
    roll = np.arctan2(-(-ax * s_ + ay * c) * np.cos(pitch), G + az)
    thrust = np.sqrt(ax**2 + ay**2 + (G + az) ** 2)
    traj = dict(
        t=t, x=xy[:, 0], y=xy[:, 1], z=z, vx=vx, vy=vy, vz=vz, roll=roll, pitch=pitch, yaw=yaw,
        thrust=thrust, roll_cmd=roll, pitch_cmd=pitch, yaw_cmd=yaw, ax=ax, ay=ay, az=az,
        terrain_z=ground, agl=z - ground,  # as the planner writes it: above the raw terrain
    )  # fmt: skip
    _write_csv(path / "trajectory.csv", TRAJECTORY_COLUMNS, traj)

    wp_idx = [int(np.argmin(np.hypot(xy[:, 0] - w[0], xy[:, 1] - w[1]))) for w in wps]
    wp_err = [float(np.hypot(*(xy[i] - w))) for i, w in zip(wp_idx, wps, strict=True)]
    agl = z - clear  # plan.json's AGL figures are above the clearance surface
    lon0, lat0 = to_ll.transform(ox, oy)
    plan = {
        "status": "optimal",
        "solver": {"name": "ipopt", "iterations": 57, "solve_time_s": 3.21, "build_time_s": 1.05},
        "total_time_s": float(t[-1]),
        "segment_durations_s": [float(t[b] - t[a]) for a, b in itertools.pairwise(wp_idx)],
        "nodes_per_segment": [60, 60],
        "waypoints_local_m": wps.tolist(),
        "waypoint_tolerance_m": 0.5,
        "waypoint_errors_m": wp_err,
        "agl": {
            "min_m": float(agl.min()),
            "max_m": float(agl.max()),
            "rms_error_m": float(np.sqrt(np.mean((agl - H_DES) ** 2))),
            "dense_min_m": float(agl.min() - 0.01),
        },
        "altitude": {"desired_m": 3.0, "min_m": 2.5, "max_m": 3.5},
        "cost": {"terrain": 1.5, "time": float(t[-1]), "accel": 0.8, "yaw": 0.1, "total": float(t[-1]) + 2.4},
        "crs": crs,
        "origin": {"x": ox, "y": oy, "lon": float(lon0), "lat": float(lat0)},
        "mission": mission.model_dump(mode="json"),
    }
    (path / "plan.json").write_text(json.dumps(plan, indent=2))

    ll = np.array(to_ll.transform(gx[[0, -1]] + ox, gy[[0, -1]] + oy))
    folder = Folder(
        path=path,
        crs=crs,
        origin=(ox, oy),
        waypoints_lonlat=wps_ll,
        waypoints_local=wps,
        terrain=terrain,
        clearance=clearance,
        bounds_lonlat=(float(ll[0].min()), float(ll[1].min()), float(ll[0].max()), float(ll[1].max())),
    )
    if with_flight:
        _write_flight(path, traj, terrain, clearance, rng)
    return folder


def _write_flight(
    path: Path,
    traj: dict[str, np.ndarray],
    terrain: Surface,
    clearance: Surface,
    rng: np.random.Generator,
) -> None:
    rate = 50.0
    t_take, t_land = 8.0, 6.0
    t_plan = traj["t"]
    T = t_take + t_plan[-1] + t_land
    t = np.arange(0.0, T, 1 / rate)
    tau = np.clip(t - t_take, 0, t_plan[-1])

    def ref(name: str) -> np.ndarray:
        return np.interp(tau, t_plan, traj[name])

    x_ref, y_ref, z_ref = ref("x"), ref("y"), ref("z")
    ground0 = float(clearance([[traj["y"][0], traj["x"][0]]])[0])
    ground1 = float(clearance([[traj["y"][-1], traj["x"][-1]]])[0])
    up = np.clip(t / t_take, 0, 1)
    down = np.clip((T - t) / t_land, 0, 1)
    z_ref = np.where(t < t_take, ground0 + up * (z_ref - ground0), z_ref)
    z_ref = np.where(t > T - t_land, ground1 + down * (z_ref - ground1), z_ref)
    phase = np.where(t < t_take, "takeoff", np.where(t > T - t_land, "land", "track"))

    def lowpass_noise(sigma: float, tc: float) -> np.ndarray:
        w = rng.normal(0, 1, t.size)
        a = np.exp(-1 / (rate * tc))
        out = np.empty_like(w)
        acc = 0.0
        for i, wi in enumerate(w):
            acc = a * acc + np.sqrt(1 - a * a) * wi
            out[i] = acc
        return sigma * out

    x = x_ref + 0.06 + lowpass_noise(0.05, 2.0)
    y = y_ref + lowpass_noise(0.05, 2.0)
    z = z_ref + lowpass_noise(0.04, 1.5)
    vx, vy, vz = (np.gradient(c, t) for c in (x, y, z))
    yaw = ref("yaw")
    roll, pitch = ref("roll") + lowpass_noise(0.01, 0.5), ref("pitch") + lowpass_noise(0.01, 0.5)
    f_wind = 0.5 * 1.2 * 0.1 * 16.0  # drag of 4 m/s wind on about 0.1 m^2 [N]
    fx_true = f_wind + lowpass_noise(0.25, 3.0)
    fy_true = lowpass_noise(0.15, 3.0)
    fz_true = lowpass_noise(0.1, 3.0)

    def lag(v: np.ndarray, tc: float) -> np.ndarray:
        a = np.exp(-1 / (rate * tc))
        out = np.empty_like(v)
        acc = 0.0
        for i, vi in enumerate(v):
            acc = a * acc + (1 - a) * vi
            out[i] = acc
        return out

    fx_est, fy_est, fz_est = lag(fx_true, 0.4), lag(fy_true, 0.4), lag(fz_true, 0.4)
    ground = terrain(np.stack([y, x], axis=1))
    agl = z - clearance(np.stack([y, x], axis=1))
    solve_ms = np.where(phase == "track", rng.lognormal(np.log(2.0), 0.25, t.size), np.nan)
    airborne = (agl > 0.05).astype(float)
    cols = dict(
        t=t, phase=phase, x=x, y=y, z=z, vx=vx, vy=vy, vz=vz, roll=roll, pitch=pitch, yaw=yaw,
        x_est=x + rng.normal(0, 0.01, t.size), y_est=y + rng.normal(0, 0.01, t.size),
        z_est=z + rng.normal(0, 0.01, t.size), x_ref=x_ref, y_ref=y_ref, z_ref=z_ref,
        thrust_cmd=np.full(t.size, G) + lowpass_noise(0.2, 0.5), roll_cmd=roll, pitch_cmd=pitch, yaw_cmd=yaw,
        fx_est=fx_est, fy_est=fy_est, fz_est=fz_est, fx_true=fx_true, fy_true=fy_true, fz_true=fz_true,
        terrain_z=ground, clearance_z=z - agl, agl=agl, airborne=airborne, solve_time_ms=solve_ms,
        controller_ok=np.where(phase == "track", "1", ""),
    )  # fmt: skip
    _write_csv(path / "flight.csv", FLIGHT_COLUMNS, cols)

    track = phase == "track"
    err = np.sqrt((x - x_ref) ** 2 + (y - y_ref) ** 2 + (z - z_ref) ** 2)[track]
    f_err = np.sqrt((fx_est - fx_true) ** 2 + (fy_est - fy_true) ** 2 + (fz_est - fz_true) ** 2)
    phases = []
    for name in ("takeoff", "track", "land"):
        sel = t[phase == name]
        phases.append(
            {
                "name": name,
                "kind": name,
                "start": float(sel[0]),
                "end": float(sel[-1] + 1 / rate),
                "status": "done",
            }
        )
    flight = {
        "exit_status": "complete",
        "phases": phases,
        "tracking": {"rms_m": float(np.sqrt(np.mean(err**2))), "max_m": float(err.max())},
        "agl": {
            "min_m": float(agl[track].min()),
            "rms_error_m": float(np.sqrt(np.mean((agl[track] - H_DES) ** 2))),
        },
        "mpc": {
            "solve_time_ms": {
                "p50": float(np.nanpercentile(solve_ms, 50)),
                "p99": float(np.nanpercentile(solve_ms, 99)),
                "max": float(np.nanmax(solve_ms)),
            },
            "failures": 0,
        },
        "ekf": {"force_rms_error_n": float(np.sqrt(np.mean(f_err**2)))},
        "sim": {"real_time_factor": 3.7, "duration_s": float(T)},
        "wind": {"mean_mps": [4.0, 0.0, 0.0], "turbulence": "light"},
    }
    (path / "flight.json").write_text(json.dumps(flight, indent=2))
