"""The mission file: pydantic models and a YAML loader with clear errors.

A mission file is YAML; see ``docs/mission.md`` and ``examples/`` for complete
files. :func:`load_mission` validates it and raises :class:`InputError` with one
line naming the file and the field path (``planner.weights.time``) on any
unknown key, wrong type or inconsistent value.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationError,
    field_validator,
    model_validator,
)

from terrainflight._util.files import read_yaml
from terrainflight.errors import InputError
from terrainflight.survey_geometry import (
    SurveyError,
    SurveyPattern,
    generate_survey,
    make_polygon,
    survey_polygon,
)
from terrainflight.vehicles.params import VehicleParams, resolve_vehicle

_STRICT = ConfigDict(frozen=True, extra="forbid")


class _Section(BaseModel):
    model_config = _STRICT


# --------------------------------------------------------------------------- #
# terrain
# --------------------------------------------------------------------------- #
WALL_RESOLUTION_M = 0.25
"""Default grid spacing of a synthetic wall [m]: four nodes across each 1 m flank."""


class SyntheticTerrain(_Section):
    """A generated terrain for tests and the paper's scenarios (local metres)."""

    kind: Literal["flat", "slope", "hills", "wall"] = Field(description="terrain shape")
    size_m: tuple[float, float] = Field((200.0, 200.0), description="extent east, north [m]")
    resolution_m: float = Field(1.0, gt=0, description="grid spacing [m]")
    base_m: float = Field(0.0, description="base elevation [m]")
    slope_deg: float = Field(10.0, gt=-80, lt=80, description="slope toward +x (kind=slope) [deg]")
    height_m: float = Field(7.0, description="wall or hill height [m]")
    width_m: float = Field(0.9, gt=0, description="wall thickness along x [m]")
    position_m: float = Field(0.0, description="wall centre x, local frame [m]")
    hills: int = Field(5, ge=1, description="number of Gaussian hills (kind=hills)")
    hill_sigma_m: float = Field(20.0, gt=0, description="hill standard deviation [m]")
    seed: int = Field(0, description="random seed for the hills layout")
    edge_m: float = Field(
        1.0, ge=0, description="width of the smooth flanks outside the wall box (kind=wall) [m]"
    )

    @model_validator(mode="before")
    @classmethod
    def _wall_resolution(cls, data: Any) -> Any:
        # a wall needs a fine grid to resolve its flanks (see docs/terrain.md)
        if isinstance(data, Mapping) and data.get("kind") == "wall" and "resolution_m" not in data:
            return {**data, "resolution_m": WALL_RESOLUTION_M}
        return data

    @model_validator(mode="after")
    def _extent(self) -> SyntheticTerrain:
        if min(self.size_m) <= 4 * self.resolution_m:
            raise ValueError("size_m must span more than four grid cells")
        return self


class FootprintConfig(_Section):
    """Vehicle footprint for clearance (beyond the paper's point vehicle)."""

    enabled: bool = Field(True, description="measure height above the footprint clearance surface")
    radius_m: float | None = Field(None, gt=0, description="footprint radius; default: vehicle radius [m]")
    margin_m: float = Field(0.5, ge=0, description="extra horizontal safety margin [m]")


class PlanningDemConfig(_Section):
    """A degraded copy of the terrain to plan on, while the flight meets the original.

    Models a planning DEM worse than the ground truth (e.g. SRTM-like: a coarse
    grid with a bias and a slope error over a 1 m lidar). Applied in this order:
    resample to ``resolution_m``, shift horizontally, tilt, add the bias, add
    white noise per node. See :mod:`terrainflight.terrain.degrade`.
    """

    resolution_m: float | None = Field(
        None, gt=0, description="resample the planning DEM to this spacing [m]"
    )
    bias_m: float = Field(0.0, description="constant vertical offset of the planning DEM [m]")
    slope_deg: float = Field(0.0, gt=-10, lt=10, description="tilt error of the planning DEM [deg]")
    slope_direction_deg: float = Field(
        0.0, description="direction the tilt rises toward, counter-clockwise from east [deg]"
    )
    noise_m: float = Field(0.0, ge=0, description="std of white noise added per planning node [m]")
    shift_m: tuple[float, float] = Field((0.0, 0.0), description="horizontal shift east, north [m]")
    seed: int = Field(0, description="random seed of the noise")


class TerrainConfig(_Section):
    """Where the terrain comes from and how it is prepared."""

    dem: Path | None = Field(None, description="DEM raster, any GDAL format; relative to the mission file")
    synthetic: SyntheticTerrain | None = Field(None, description="generated terrain instead of a DEM")
    crop_margin_m: float = Field(60.0, ge=0, description="margin around the waypoints when cropping [m]")
    resolution_m: float | None = Field(None, gt=0, description="resample to this planning resolution [m]")
    max_fill_cells: int = Field(16, ge=0, description="largest nodata hole filled from neighbours [cells]")
    smoothing: float = Field(0.0, ge=0, description="B-spline smoothing factor (0 = interpolate)")
    corridor_halfwidth_m: float = Field(
        10.0, ge=0, description="half-width around each waypoint segment that must have data [m]"
    )
    footprint: FootprintConfig = Field(FootprintConfig(), description="footprint clearance settings")
    uncertainty_m: float | Literal["auto"] = Field(
        0.0,
        description="vertical uncertainty of the planning DEM, added to h- when planning [m]; "
        "'auto' derives it from the planning grid's resolution and slope",
    )
    planning: PlanningDemConfig | None = Field(
        None, description="plan on a degraded copy of the terrain (the flight meets the original)"
    )

    @field_validator("uncertainty_m")
    @classmethod
    def _uncertainty(cls, u: float | str) -> float | str:
        if isinstance(u, float | int) and not (math.isfinite(u) and u >= 0):
            raise ValueError(f"uncertainty_m must be a finite number >= 0 or 'auto', got {u}")
        return u

    @model_validator(mode="after")
    def _one_source(self) -> TerrainConfig:
        if (self.dem is None) == (self.synthetic is None):
            raise ValueError("give exactly one of 'dem' or 'synthetic'")
        return self


# --------------------------------------------------------------------------- #
# waypoints and altitude
# --------------------------------------------------------------------------- #
class WaypointsConfig(_Section):
    """Horizontal waypoints and the CRS they are given in."""

    crs: str = Field("local", description="'local' (m east/north of DEM centre), 'dem', or an EPSG code")
    points: list[tuple[float, float]] = Field(
        description="waypoints (x, y) or (lon, lat) for EPSG:4326; at least two"
    )

    @field_validator("points")
    @classmethod
    def _enough(cls, pts: list[tuple[float, float]]) -> list[tuple[float, float]]:
        if len(pts) < 2:
            raise ValueError(f"at least 2 waypoints are needed, got {len(pts)}")
        for i, (a, b) in enumerate(pts):
            if not (math.isfinite(a) and math.isfinite(b)):
                raise ValueError(f"waypoint {i} is not finite")
        for i in range(1, len(pts)):
            if pts[i] == pts[i - 1]:
                raise ValueError(f"waypoints {i - 1} and {i} coincide")
        return pts

    @field_validator("crs")
    @classmethod
    def _crs(cls, crs: str) -> str:
        c = crs.strip()
        if c.lower() in ("local", "dem"):
            return c.lower()
        if c.upper().startswith("EPSG:") and c[5:].isdigit():
            return c.upper()
        raise ValueError(f"unknown CRS {crs!r}; use 'local', 'dem' or 'EPSG:<code>'")


class SurveyConfig(_Section):
    """An area flown as a lawnmower pattern instead of listed waypoints (see docs/mission.md)."""

    polygon: list[tuple[float, float]] | None = Field(
        None, description="outer ring (x, y) or (lon, lat) for EPSG:4326; at least 3 points"
    )
    holes: list[list[tuple[float, float]]] = Field([], description="rings cut out of the polygon")
    file: Path | None = Field(
        None, description="GeoJSON (.geojson/.json) or KML file with one polygon; relative to the mission"
    )
    crs: str | None = Field(
        None,
        description="CRS of the polygon: 'local', 'dem' or EPSG:<code>; default local, EPSG:4326 for a file",
    )
    spacing_m: float = Field(gt=0, description="distance between adjacent lines [m]")
    heading_deg: float | Literal["auto"] = Field(
        "auto", description="compass bearing of the lines [deg], or 'auto' for the fewest lines (turns)"
    )
    overshoot_m: float = Field(0.0, ge=0, description="extension of every line beyond the boundary [m]")
    start: Literal["south-west", "south-east", "north-west", "north-east"] = Field(
        "south-west", description="corner of the polygon's bounding box the pattern starts at"
    )
    min_line_m: float = Field(
        1.0, gt=0, description="shorter pieces of a line inside the polygon are dropped [m]"
    )

    @field_validator("crs")
    @classmethod
    def _crs(cls, crs: str | None) -> str | None:
        return None if crs is None else WaypointsConfig._crs(crs)

    @field_validator("heading_deg")
    @classmethod
    def _heading(cls, h: float | str) -> float | str:
        if isinstance(h, float) and not math.isfinite(h):
            raise ValueError("heading_deg is not finite")
        return h

    @model_validator(mode="after")
    def _source(self) -> SurveyConfig:
        if (self.polygon is None) == (self.file is None):
            raise ValueError("give exactly one of 'polygon' or 'file'")
        if self.file is not None and self.holes:
            raise ValueError("'holes' go with an inline 'polygon'; a file carries its own")
        if self.polygon is not None:  # a file is read when the mission is loaded (expand_survey)
            make_polygon(list(self.polygon), [list(h) for h in self.holes], "")  # SurveyError names the ring
        return self


class AltitudeConfig(_Section):
    """Height window (Eq. 11-12): h- above the footprint clearance surface, h_des and h+ above the ground below."""

    desired_m: float = Field(3.0, gt=0, description="desired height h_des above the ground below [m]")
    min_m: float = Field(2.5, gt=0, description="minimum height h- above the footprint clearance surface [m]")
    max_m: float | None = Field(
        3.5, description="maximum height h+ above the ground below [m]; null for none"
    )
    max_agl_m: float = Field(
        120.0, gt=0, description="ceiling for desired_m and max_m [m] (120 m: the common legal limit)"
    )

    @model_validator(mode="after")
    def _window(self) -> AltitudeConfig:
        for name in ("desired_m", "max_m"):
            value = getattr(self, name)
            if value is not None and value > self.max_agl_m:
                raise ValueError(
                    f"{name} ({value:g} m) is above max_agl_m ({self.max_agl_m:g} m, the common legal "
                    "limit); set altitude.max_agl_m higher if your airspace allows it"
                )
        if self.min_m > self.desired_m:
            raise ValueError(f"min_m ({self.min_m}) is above desired_m ({self.desired_m})")
        if self.max_m is not None:
            if self.max_m <= self.min_m:
                raise ValueError(f"min_m ({self.min_m}) is not below max_m ({self.max_m})")
            if self.desired_m > self.max_m:
                raise ValueError(f"desired_m ({self.desired_m}) is above max_m ({self.max_m})")
        return self


# --------------------------------------------------------------------------- #
# planner
# --------------------------------------------------------------------------- #
class PlannerWeights(_Section):
    """Cost weights (Eq. 11, 14, 15)."""

    terrain: float = Field(10.0, ge=0, description="k_TF on (z - h_des - h_terrain)^2 [1/(m^2 s)]")
    time: float = Field(1.0, ge=0, description="k_time on total time [1/s]")
    accel: float = Field(1.0, ge=0, description="k_a on |a|^2 [s^3/m^2]")
    yaw: float = Field(1.0, ge=0, description="k_psi on (yaw - yaw_des)^2 [1/(rad^2 s)]")
    leg_corridor: float = Field(
        10.0,
        ge=0,
        description="on the squared distance outside planner.leg_corridor_m of its leg [1/(m^2 s)]",
    )
    leg_offset: float = Field(
        1.0,
        ge=0,
        description="on the squared distance of a node from its leg's line beyond waypoint_tolerance_m, "
        "inside the corridor too; part of the leg-corridor term, off with planner.leg_corridor_m null "
        "[1/(m^2 s)]",
    )


class PlannerConfig(_Section):
    """Trajectory optimizer settings (Sec. 3)."""

    nodes_per_segment: int | Literal["auto"] = Field(
        "auto", description="collocation nodes N per waypoint segment, or 'auto'"
    )
    nodes_per_metre: float = Field(0.5, gt=0, description="node density used by 'auto' [1/m]")
    min_nodes: int = Field(10, ge=2, description="fewest nodes per segment with 'auto'")
    max_nodes: int = Field(200, ge=2, description="most nodes per segment with 'auto'")
    waypoint_tolerance_m: float = Field(0.5, gt=0, description="sigma_w of Eq. 10 [m]")
    cruise_speed_mps: float | None = Field(
        None, gt=0, description="initial-guess speed; default 80 % of the limit [m/s]"
    )
    leg_corridor_m: float | None = Field(
        1.0,
        ge=0.1,
        description="half-width of the free corridor along each leg: beyond it the distance from the leg's "
        "line is priced by weights.leg_corridor; null: no corridor term (the paper's cost) [m]",
    )
    weights: PlannerWeights = Field(PlannerWeights(), description="cost weights")
    solver: Literal["ipopt", "fatrop"] = Field("ipopt", description="NLP solver")
    max_iter: int = Field(500, ge=1, description="solver iteration limit")
    tol: float = Field(1e-6, gt=0, description="solver convergence tolerance")
    soft_max_height: Literal["auto", "never", "always"] = Field(
        "auto",
        description="make h+ soft: 'auto' relaxes it before solving where the window may be empty, 'always' at every node, 'never' nowhere",
    )
    soft_penalty: float = Field(
        1000.0,
        gt=0,
        description="exact penalty on the h+ slack integrated over time, rho sum_i dt_i s_i [1/(m s)]",
    )
    min_step_s: float = Field(0.01, gt=0, description="lower bound on the node step dt_k [s]")
    max_step_s: float = Field(1.0, gt=0, description="upper bound on the node step dt_k [s]")
    final_speed_tol_mps: float = Field(0.05, ge=0, description="|v| bound at the final node (Eq. 16) [m/s]")
    final_rate_tol_rps: float = Field(
        0.05, ge=0, description="|attitude rate| bound at the final node [rad/s]"
    )
    windows: Literal["auto", "never", "always"] = Field(
        "auto", description="plan a long mission in overlapping windows: 'auto' from windows_from_segments on"
    )
    window_segments: int = Field(6, ge=2, description="segments per planning window")
    window_commit: int = Field(5, ge=1, description="segments of a window kept before the next one starts")
    windows_from_segments: int = Field(
        16, ge=2, description="'auto' windows missions with at least this many segments"
    )

    @field_validator("nodes_per_segment")
    @classmethod
    def _nodes(cls, n: int | str) -> int | str:
        if isinstance(n, int) and n < 2:
            raise ValueError(f"nodes_per_segment must be at least 2, got {n}")
        return n

    @model_validator(mode="after")
    def _range(self) -> PlannerConfig:
        if self.min_nodes > self.max_nodes:
            raise ValueError(f"min_nodes ({self.min_nodes}) exceeds max_nodes ({self.max_nodes})")
        if self.window_commit >= self.window_segments:
            raise ValueError(
                f"window_commit ({self.window_commit}) must be below window_segments ({self.window_segments})"
            )
        if self.min_step_s >= self.max_step_s:
            raise ValueError(f"min_step_s ({self.min_step_s}) is not below max_step_s ({self.max_step_s})")
        return self


# --------------------------------------------------------------------------- #
# controller, wind, simulation
# --------------------------------------------------------------------------- #
class MpcWeights(_Section):
    """Diagonal weights of Eq. 22."""

    position: tuple[float, float, float] = Field((80.0, 80.0, 120.0), description="Q on x, y, z [1/m^2]")
    velocity: tuple[float, float, float] = Field((20.0, 20.0, 30.0), description="Q on vx, vy, vz [s^2/m^2]")
    attitude: tuple[float, float] = Field((5.0, 5.0), description="Q on roll, pitch [1/rad^2]")
    thrust: float = Field(1.0, ge=0, description="R on thrust [s^4/m^2]")
    attitude_cmd: tuple[float, float] = Field((20.0, 20.0), description="R on roll, pitch commands [1/rad^2]")
    terminal_scale: float = Field(1.0, gt=0, description="scale of the terminal weight [-]")
    terminal: Literal["riccati", "scaled_q"] = Field(
        "riccati", description="terminal weight: discrete Riccati solution at hover, or terminal_scale * Q"
    )
    slack_l1: float = Field(100.0, ge=0, description="linear penalty on soft state-bound violation [-]")
    slack_l2: float = Field(1000.0, gt=0, description="quadratic penalty on soft state-bound violation [-]")


class EkfConfig(_Section):
    """External-force EKF settings (Sec. 4.1): noise densities, gating, limits.

    The force figures are per unit mass (accelerations), so one setting serves vehicles of
    any mass; the filter multiplies them by the vehicle's mass (:meth:`force_figures_n`).
    The ``*_n`` / ``force_noise`` fields give them in newtons for one vehicle instead.
    """

    accel_noise: float = Field(0.5, gt=0, description="velocity process noise density [m/s^2/sqrt(Hz)]")
    position_noise: float = Field(0.02, gt=0, description="position process noise density [m/sqrt(s)]")
    attitude_noise: float = Field(0.05, gt=0, description="attitude process noise density [rad/sqrt(s)]")
    rate_noise: float = Field(2.0, gt=0, description="angular-rate process noise density [rad/s^1.5]")
    force_noise_mps2: float = Field(
        1.5,
        gt=0,
        description="external-force random walk per unit mass [m/s^2/sqrt(s)] (times the mass: N/sqrt(s)); "
        "follows turbulence",
    )
    meas_position_std: float = Field(0.01, gt=0, description="position measurement std [m]")
    meas_velocity_std: float = Field(0.02, gt=0, description="velocity measurement std [m/s]")
    meas_attitude_std: float = Field(0.01, gt=0, description="attitude measurement std [rad]")
    init_force_std_mps2: float = Field(
        1.5, gt=0, description="initial external-force std per unit mass [m/s^2]"
    )
    gate_chi2: float = Field(
        30.0, gt=0, description="innovation gate on the squared Mahalanobis distance (9 dof) [-]"
    )
    inflate_after: int = Field(
        3,
        ge=1,
        description="consecutive gated measurements after which the covariance is inflated to take "
        "the next one (a gust, a model error) instead of rejecting it (an isolated outlier)",
    )
    inflate_max: float = Field(100.0, gt=1, description="largest factor of one covariance inflation [-]")
    max_rejections: int = Field(
        25,
        ge=1,
        description="consecutive measurements rejected (not explained even by the inflated covariance) "
        "before the filter re-initializes: a diverged filter or a jump of the measurement",
    )
    adapt_force_noise: bool = Field(
        True,
        description="scale the force random walk by how far the velocity innovations are from white "
        "(a force the random walk lags behind: a gust, unknown drag or mass), so it is followed",
    )
    force_noise_scale_max: float = Field(
        9.0, ge=1, description="upper bound of the adaptive factor on the force random-walk variance [-]"
    )
    adapt_time_s: float = Field(
        0.5, gt=0, description="averaging time of the velocity innovations' mean and mean square [s]"
    )
    force_max_mps2: float = Field(
        15.0, gt=0, description="clamp of each external-force component per unit mass [m/s^2]"
    )
    force_noise: float | None = Field(
        None,
        gt=0,
        description="the force random walk in N/sqrt(s) for one vehicle; replaces force_noise_mps2",
    )
    init_force_std: float | None = Field(
        None, gt=0, description="the initial force std in N for one vehicle; replaces init_force_std_mps2"
    )
    force_max_n: float | None = Field(
        None, gt=0, description="the force clamp in N for one vehicle; replaces force_max_mps2"
    )
    speed_max_mps: float = Field(30.0, gt=0, description="clamp of each velocity component [m/s]")
    rate_max_rps: float = Field(10.0, gt=0, description="clamp of each Euler-angle rate [rad/s]")

    def force_figures_n(self, mass_kg: float) -> tuple[float, float, float]:
        """``(random-walk density [N/sqrt(s)], initial std [N], clamp [N])`` for a vehicle of ``mass_kg``."""
        noise = self.force_noise if self.force_noise is not None else self.force_noise_mps2 * mass_kg
        init = self.init_force_std if self.init_force_std is not None else self.init_force_std_mps2 * mass_kg
        clamp = self.force_max_n if self.force_max_n is not None else self.force_max_mps2 * mass_kg
        return noise, init, clamp


class ControllerConfig(_Section):
    """NMPC and EKF settings (Sec. 4)."""

    rate_hz: float = Field(50.0, gt=0, le=500, description="control rate [Hz]")
    dt_s: float = Field(0.1, gt=0, description="prediction step [s]")
    horizon: int = Field(20, ge=2, le=200, description="prediction steps N")
    qp_solver: Literal["hpipm", "qpoases"] = Field("hpipm", description="QP solver of the RTI")
    weights: MpcWeights = Field(MpcWeights(), description="cost weights")
    use_ekf: bool = Field(True, description="feed the EKF's external-force estimate forward")
    hover_thrust: float | None = Field(
        None,
        gt=0,
        lt=1,
        description="normalized 0..1 thrust that hovers [-]; default: derived from the airframe "
        "(weight / maximum thrust); set it to a measured value (PX4 MPC_THR_HOVER) for a real vehicle",
    )
    qp_max_iter: int = Field(50, ge=1, description="QP solver iteration limit per control step")
    jit: bool = Field(
        True, description="compile NMPC linearization and EKF step with the C compiler (falls back if none)"
    )
    qp_warm_start: bool = Field(True, description="start HPIPM from the shifted previous solution")
    riccati_first: bool = Field(
        True,
        description="solve each QP by the Riccati recursion (backward pass in the preparation) and keep "
        "that exact solution when no input or soft state bound binds; HPIPM solves the others (needs jit)",
    )
    qp_tol: float = Field(
        1e-5, gt=0, description="HPIPM residual tolerance (stationarity, equality, complementarity)"
    )
    hpipm_mode: Literal["speed_abs", "speed", "balance", "robust"] = Field(
        "speed", description="HPIPM interior-point preset"
    )
    max_consecutive_failures: int = Field(
        5, ge=1, description="failed QPs in a row before the NMPC re-initializes and commands hover"
    )
    ekf: EkfConfig = Field(EkfConfig(), description="external-force EKF settings")


class GustConfig(_Section):
    """A discrete "1 - cosine" gust (see :mod:`terrainflight.wind`)."""

    t_s: float = Field(ge=0, description="start time of the gust [s]")
    duration_s: float = Field(gt=0, description="duration; the peak is at mid-gust [s]")
    amplitude_mps: float = Field(description="peak air speed added [m/s]")
    direction_deg: float = Field(
        0.0, description="direction the air moves toward, counter-clockwise from east [deg]"
    )
    elevation_deg: float = Field(0.0, ge=-90, le=90, description="upward tilt of the gust direction [deg]")


class WindConfig(_Section):
    """Wind acting on the simulated vehicle."""

    mean_mps: tuple[float, float, float] = Field((0.0, 0.0, 0.0), description="mean wind, ENU [m/s]")
    turbulence: Literal["none", "light", "moderate", "severe"] = Field("none", description="Dryden intensity")
    gusts: list[GustConfig] = Field(
        default_factory=list, description="discrete gusts {t_s, duration_s, amplitude_mps, direction_deg}"
    )
    seed: int = Field(0, description="random seed")
    w20_mps: float | None = Field(
        None,
        gt=0,
        description="wind speed at 20 ft that sets the Dryden intensity; overrides 'turbulence' [m/s]",
    )
    reference_height_m: float | None = Field(
        None, gt=0, description="height for the Dryden scale lengths; default the desired height [m]"
    )
    min_advection_mps: float = Field(
        1.0, gt=0, description="smallest speed carrying the frozen turbulence field past the vehicle [m/s]"
    )


class MismatchConfig(_Section):
    """How the simulated vehicle differs from the model the controller and autopilot use.

    Every entry is a ratio true / modelled: ``mass_scale: 1.2`` flies a vehicle
    20 % heavier than the parameters say; ``tau_scale: 1.3`` means the true
    attitude loop is 30 % slower than the NMPC's first-order model (the model's
    time constants are divided by it; the simulated inner loop stays as it is).
    """

    mass_scale: float = Field(1.0, gt=0, description="true mass / modelled mass [-]")
    drag_scale: float = Field(1.0, ge=0, description="true rotor drag / modelled drag [-]")
    max_thrust_scale: float = Field(1.0, gt=0, description="true maximum thrust / modelled [-]")
    tau_scale: float = Field(1.0, gt=0, description="true attitude time constant / the NMPC model's [-]")
    gain_scale: float = Field(1.0, gt=0, description="true attitude gain K / the NMPC model's [-]")

    @property
    def active(self) -> bool:
        """Whether any entry differs from 1."""
        return any(v != 1.0 for v in self.model_dump().values())


DEFAULT_MAX_DURATION_S = 600.0
"""Simulated-time limit of a :class:`~terrainflight.sim.Simulator` without ``max_duration_s`` [s]."""


class FaultsConfig(_Section):
    """Faults injected into the simulated flight (``docs/faults.md``).

    Times count from the start of the follow phase when the mission is flown
    (:func:`~terrainflight.flight.fly.fly_mission`), from t = 0 in a bare
    :class:`~terrainflight.sim.simulator.Simulator`. A fault is off while its
    time is null.
    """

    rotor: int = Field(0, ge=0, description="index of the rotor that fails (airframe order)")
    rotor_time_s: float | None = Field(None, ge=0, description="when the rotor fails [s]")
    rotor_thrust_factor: float = Field(
        0.0, ge=0, le=1, description="thrust the failed rotor still gives, share of its command (0: stopped)"
    )
    gps_jump_m: float = Field(5.0, ge=0, description="horizontal position jump of the estimate [m]")
    gps_jump_heading_deg: float = Field(
        0.0, description="direction of the jump, from east toward north [deg]"
    )
    gps_jump_time_s: float | None = Field(None, ge=0, description="when the position estimate jumps [s]")
    gps_jump_duration_s: float = Field(5.0, gt=0, description="how long the jump lasts [s]")
    gps_jump_hold_m: float = Field(
        1.0, gt=0, description="a jump of the position estimate larger than this switches to hold [m]"
    )
    delay_spike_s: float = Field(0.2, ge=0, description="extra estimate latency of the spike [s]")
    delay_time_s: float | None = Field(None, ge=0, description="when the delay spike starts [s]")
    delay_duration_s: float = Field(1.0, gt=0, description="how long the delay spike lasts [s]")
    gust_mps: float = Field(15.0, ge=0, description="horizontal gust speed added to the wind [m/s]")
    gust_heading_deg: float = Field(0.0, description="direction the gust blows toward, from east [deg]")
    gust_time_s: float | None = Field(None, ge=0, description="when the gust starts [s]")
    gust_duration_s: float = Field(5.0, gt=0, description="how long the gust lasts [s]")
    safe_height_m: float = Field(
        3.0, gt=0, description="height above the ground below to climb to before a fault landing [m]"
    )

    @property
    def any(self) -> bool:
        """Whether any fault is scheduled."""
        return any(
            t is not None
            for t in (self.rotor_time_s, self.gps_jump_time_s, self.delay_time_s, self.gust_time_s)
        )


class SimulationConfig(_Section):
    """Closed-loop simulation settings (Sec. 5.4)."""

    plant_rate_hz: float = Field(400.0, ge=100, description="plant integration rate [Hz]")
    estimate_rate_hz: float = Field(100.0, gt=0, description="autopilot state-estimate rate [Hz]")
    position_noise_m: float = Field(0.005, ge=0, description="estimate position noise std [m]")
    velocity_noise_mps: float = Field(0.01, ge=0, description="estimate velocity noise std [m/s]")
    attitude_noise_rad: float = Field(0.002, ge=0, description="estimate attitude noise std [rad]")
    estimate_delay_s: float = Field(0.0, ge=0, description="estimate latency [s]")
    position_bias_m: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="estimate position bias [m]"
    )
    velocity_bias_mps: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="estimate velocity bias [m/s]"
    )
    attitude_bias_rad: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="estimate roll, pitch, yaw bias [rad]"
    )
    gyro_noise_rps: float = Field(0.0, ge=0, description="noise std of the rates the autopilot reads [rad/s]")
    collision: bool = Field(True, description="end the run as crashed when the vehicle hits the terrain")
    takeoff_height_m: float | None = Field(
        None, gt=0, description="take-off height above terrain; default desired_m [m]"
    )
    max_duration_s: float | None = Field(
        None,
        gt=0,
        description=(
            "abort after this simulated time; default: derived from the plan (the sum of the phase "
            "limits of terrainflight.app.mission.phase_limits), 600 s for a bare Simulator [s]"
        ),
    )
    seed: int = Field(0, description="random seed")
    inner_loop: Literal["compiled", "python"] = Field(
        "compiled",
        description="plant + autopilot inner loops between control steps: one compiled call per control "
        "period (interpreted without a C compiler), or the Python reference",
    )
    mismatch: MismatchConfig = Field(MismatchConfig(), description="plant/model mismatch (true / modelled)")
    link_loss_s: float | None = Field(
        None, ge=0, description="offboard setpoints stop this long after the follow phase starts [s]"
    )
    faults: FaultsConfig = Field(
        FaultsConfig(), description="faults injected into the flight (docs/faults.md)"
    )

    def duration_limit_s(self) -> float:
        """``max_duration_s``, or :data:`DEFAULT_MAX_DURATION_S` when it is not given [s]."""
        return DEFAULT_MAX_DURATION_S if self.max_duration_s is None else self.max_duration_s


class Mission(_Section):
    """A whole mission file."""

    name: str = Field("mission", description="mission name, used in reports")
    terrain: TerrainConfig
    waypoints: WaypointsConfig | None = Field(
        None, description="waypoints to fly; generated from 'survey' when that is given instead"
    )
    survey: SurveyConfig | None = Field(None, description="an area to fly as a lawnmower pattern")
    altitude: AltitudeConfig = AltitudeConfig()
    planner: PlannerConfig = PlannerConfig()
    vehicle: str | dict[str, Any] = Field(
        "friends-hexacopter",
        description="preset name, parameter mapping {preset: NAME, ...overrides}, or "
        "{file: VEHICLE.yaml, ...overrides} (relative to the mission file)",
    )
    controller: ControllerConfig = ControllerConfig()
    wind: WindConfig = WindConfig()
    simulation: SimulationConfig = SimulationConfig()
    source: Path | None = Field(None, description="file the mission was loaded from (set by the loader)")
    _vehicle_read: tuple[str | dict[str, Any], VehicleParams] | None = PrivateAttr(None)
    """The vehicle entry the loader read and its parameters (:func:`read_vehicle_file`)."""

    @field_validator("vehicle")
    @classmethod
    def _vehicle(cls, v: str | dict[str, Any]) -> str | dict[str, Any]:
        if isinstance(v, dict) and "file" in v:
            # a vehicle file (e.g. from `terrainflight identify`), with overrides: only its shape
            # here; the loader reads it after validation (read_vehicle_file)
            if not isinstance(v["file"], str):
                raise ValueError("'file' must be the path of a vehicle YAML file")
            return v
        resolve_vehicle(v)  # a preset and its overrides, no file: raises ValueError naming the field
        return v

    @model_validator(mode="after")
    def _route(self) -> Mission:
        # a survey's waypoints are generated by the loader (expand_survey); a saved mission carries both
        if self.survey is None and self.waypoints is None:
            raise ValueError("waypoints: Field required (or give a 'survey' area)")
        return self

    def survey_pattern(self) -> SurveyPattern | None:
        """The :class:`~terrainflight.survey_geometry.SurveyPattern` of a survey mission (None otherwise).

        Reads the polygon file (and the DEM's CRS for a survey in ``crs: dem``).

        Raises
        ------
        SurveyError
            An unreadable polygon file, or a survey that yields no pattern.
        """
        if self.survey is None:
            return None
        return generate_survey(self.survey, self.base_dir(), self.dem_path())

    def vehicle_params(self) -> VehicleParams:
        """The resolved vehicle parameters (a ``vehicle: {file: ...}`` is read relative to the mission).

        A file the loader has read (:func:`read_vehicle_file`) is not read again.
        """
        if self._vehicle_read is not None and self._vehicle_read[0] == self.vehicle:
            return self._vehicle_read[1]
        return resolve_vehicle(self.vehicle, self.base_dir())

    def base_dir(self) -> Path:
        """Folder that relative paths in the mission are taken from."""
        return self.source.parent if self.source is not None else Path.cwd()

    def dem_path(self) -> Path | None:
        """Absolute path of the DEM, or None for a synthetic terrain."""
        if self.terrain.dem is None:
            return None
        dem = Path(self.terrain.dem).expanduser()
        return dem if dem.is_absolute() else (self.base_dir() / dem)


def _loc(loc: tuple[int | str, ...]) -> str:
    parts: list[str] = []
    for item in loc:
        if isinstance(item, int):
            parts.append(f"[{item}]")
        elif item in ("function-after", "function-before") or "[" in str(item):
            continue
        else:
            parts.append(("." if parts else "") + str(item))
    return "".join(parts) or "(top level)"


def format_validation_error(exc: ValidationError, source: str) -> str:
    """One line naming the file and the field path of the first error."""
    err = exc.errors()[0]
    where = _loc(tuple(err["loc"]))
    msg = err["msg"].removeprefix("Value error, ")
    if err["type"] == "extra_forbidden":
        msg = "unknown key"
    if where == "(top level)" and msg.startswith("waypoints: "):
        where, msg = msg.split(": ", 1)  # a route error found with the whole mission: name its field
    more = len(exc.errors()) - 1
    tail = f" (and {more} more error{'s' if more > 1 else ''})" if more else ""
    return f"{source}: {where}: {msg}{tail}"


def mission_from_dict(data: Mapping[str, Any], source: Path | None = None) -> Mission:
    """Validate a mission mapping.

    Raises
    ------
    InputError
        Naming ``source`` and the field path.
    """
    name = str(source) if source is not None else "mission"
    if not isinstance(data, Mapping):
        raise InputError(f"{name}: expected a mapping at the top level, got {type(data).__name__}")
    if "source" in data:
        raise InputError(f"{name}: source: unknown key")
    try:
        mission = Mission.model_validate({**data, "source": source})
    except ValidationError as exc:
        raise InputError(format_validation_error(exc, name)) from None
    return expand_survey(read_vehicle_file(mission))


def read_vehicle_file(mission: Mission) -> Mission:
    """The mission with its ``vehicle: {file: ...}`` read (the mission itself without a file).

    Run after validation, which only checks the entry's shape: the file is read here, once,
    relative to the mission file, and :meth:`Mission.vehicle_params` returns its parameters
    without reading it again.

    Raises
    ------
    InputError
        Naming the mission file, the ``vehicle`` field and the vehicle file: a missing or
        invalid file, or overrides that do not apply to it.
    """
    if not (isinstance(mission.vehicle, dict) and "file" in mission.vehicle):
        return mission
    name = str(mission.source) if mission.source is not None else "mission"
    try:
        params = resolve_vehicle(mission.vehicle, mission.base_dir())
    except ValidationError as exc:
        raise InputError(format_validation_error(exc, f"{name}: vehicle")) from None
    except ValueError as exc:  # InputError (the file) is a ValueError too
        raise InputError(f"{name}: vehicle: {exc}") from None
    mission._vehicle_read = (mission.vehicle, params)
    return mission


def expand_survey(mission: Mission) -> Mission:
    """The mission with its survey's lawnmower waypoints (the mission itself without a survey).

    Run after validation: it reads the polygon file (and the DEM's CRS for a
    survey in ``crs: dem``). A mission that carries both ``waypoints`` and a
    ``survey`` (a saved one, e.g. ``plan.json``) must carry the survey's own waypoints.

    Raises
    ------
    InputError
        Naming the mission file and the survey field: an unreadable or invalid
        polygon file, a survey that yields no line, or waypoints that are not the survey's.
    """
    if mission.survey is None:
        return mission
    name = str(mission.source) if mission.source is not None else "mission"
    try:
        survey_polygon(mission.survey, mission.base_dir())
    except SurveyError as exc:
        raise InputError(f"{name}: survey: {exc}") from None
    try:
        pattern = generate_survey(mission.survey, mission.base_dir(), mission.dem_path())
    except SurveyError as exc:
        raise InputError(f"{name}: survey.{exc}") from None
    generated = WaypointsConfig(crs=pattern.crs, points=[tuple(map(float, p)) for p in pattern.waypoints])
    given = mission.waypoints
    if given is not None:
        # a saved mission (plan.json) carries both; anything else is ambiguous
        same = given.crs == generated.crs and len(given.points) == len(generated.points)
        if not same or not all(
            math.isclose(a, c, rel_tol=0, abs_tol=1e-6) and math.isclose(b, d, rel_tol=0, abs_tol=1e-6)
            for (a, b), (c, d) in zip(given.points, generated.points, strict=True)
        ):
            raise InputError(f"{name}: (top level): give 'waypoints' or a 'survey' area, not both")
    return mission.model_copy(update={"waypoints": generated})


def load_mission(path: str | Path) -> Mission:
    """Load and validate a mission YAML file.

    Parameters
    ----------
    path : str or Path
        The mission file.

    Returns
    -------
    Mission

    Raises
    ------
    InputError
        Missing or unreadable file, invalid YAML, or invalid content; the
        message names the file and the field.
    """
    path = Path(path)
    data = read_yaml(path, "mission file")
    return mission_from_dict(data, source=path.resolve())
