"""Scenario files (TOML): the turbine, the flight, the camera, the GPS/IMU errors and the goals of one SITL run.

The format is documented in ``sitl/scenarios/README.md``. :func:`load_scenario` takes a path or the name of a
packaged scenario (``onshore_default``, ``offshore_large``, ``hard_drift``); every error is one line
(:class:`~companion.errors.ConfigError`) naming the file and the key.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace
from enum import Enum
from functools import cached_property
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from companion.core.camera import CameraIntrinsics
from companion.core.frames import CameraMount, FloatArray
from companion.core.skeleton import TurbineModel
from companion.errors import ConfigError, ValidationError
from companion.io.calibration import parse_camera_table
from companion.io.dataclass_table import parse_dataclass
from companion.io.tomlfile import Table, read_toml
from companion.io.turbine_file import EXAMPLES as TURBINE_EXAMPLES
from companion.io.turbine_file import load_turbine, parse_turbine
from sitl.flight import FlightOptions, Trajectory, TrajectorySamples, ViewGap, build_trajectory
from sitl.gps_imu_error import PROFILES, ErrorConfig, ErrorModel, profile_config
from sitl.inspection_plan import InspectionPlan, PlanOptions, plan_inspection

log = logging.getLogger(__name__)

#: Where the packaged scenarios live.
SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"
DEFAULT_SCENARIO = "onshore_default"
#: A fixed camera pitched up 15 deg: the drone looks up at the tower and rotor from below and, with the
#: body's +-10 deg aim pitch, still sees the hub from beside the blades (see sitl/inspection_plan.py).
DEFAULT_MOUNT = CameraMount(offset_frd_m=(0.1, 0.0, 0.05), pitch_deg=15.0)
DEFAULT_INTRINSICS = CameraIntrinsics.from_fov(640, 480, 90.0)


class TurbineFrameTrajectory(Trajectory):
    """The ground truth as seen from the surveyed turbine: the true flight moved by the rigid map that takes
    the true turbine onto the surveyed one (a yaw of ``yaw_rad`` about the true tower axis, then the base's
    shift). What the drone's pose relative to the turbine means in the frame the companion is given; with no
    survey error it is the true flight. Scoring uses it (:meth:`Scenario.scoring_trajectory`)."""

    def __init__(self, base: Trajectory, tower_base_ned_m: FloatArray, shift_ned_m: FloatArray, yaw_rad: float):
        self.__dict__.update(base.__dict__)
        self._c = np.asarray(tower_base_ned_m, dtype=np.float64)
        self._shift = np.asarray(shift_ned_m, dtype=np.float64)
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        self._Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        self._qz = np.array([math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2)])

    def sample(self, time_usec: NDArray[np.int64] | list[int]) -> TrajectorySamples:
        s = super().sample(time_usec)
        pos = (s.pos_ned_m - self._c) @ self._Rz.T + self._c + self._shift
        w, x, y, z = self._qz
        q = s.q_wxyz
        # qz * q (a yaw about the world's down axis)
        qn = np.stack(
            [
                w * q[:, 0] - z * q[:, 3],
                w * q[:, 1] - z * q[:, 2],
                w * q[:, 2] + z * q[:, 1],
                w * q[:, 3] + z * q[:, 0],
            ],
            axis=1,
        )
        qn *= np.where(qn[:, :1] < 0, -1.0, 1.0)
        # body rates and specific force are in the body frame: a yaw of the world leaves them as they are
        return TrajectorySamples(
            s.time_usec, pos, s.vel_ned_m_s @ self._Rz.T, qn, s.ang_vel_frd_rad_s, s.accel_frd_m_s2, s.armed, s.in_air
        )


class GapMode(Enum):
    """How the camera loses the turbine during a view gap."""

    YAW_AWAY = "yaw_away"  # the vehicle turns away (the flight's attitude changes; telemetry shows it)
    BLANK = "blank"  # the camera delivers frames without the turbine (fog, glare); the flight is unchanged


@dataclass(frozen=True)
class ScenarioViewGap:
    """A time window (seconds from the flight's start) in which the camera sees nothing of the turbine."""

    start_s: float
    end_s: float
    mode: GapMode = GapMode.YAW_AWAY
    yaw_offset_deg: float = 180.0
    ramp_s: float = 2.0

    def __post_init__(self) -> None:
        ViewGap(self.start_s, self.end_s, self.yaw_offset_deg, self.ramp_s)  # validates

    def contains(self, time_usec: int) -> bool:
        return self.start_s * 1e6 <= time_usec <= self.end_s * 1e6


@dataclass(frozen=True)
class CameraSpec:
    """The simulated camera: intrinsics, frame rate and mount on the body."""

    intrinsics: CameraIntrinsics
    fps: float = 15.0
    mount: CameraMount = DEFAULT_MOUNT

    def __post_init__(self) -> None:
        if not 0.5 <= self.fps <= 240.0:
            raise ValidationError(f"camera fps must be within [0.5, 240], got {self.fps}")


@dataclass(frozen=True)
class Goals:
    """Pass/fail thresholds a ``sitl fly`` report is judged against (None = not judged)."""

    estimate_translation_rmse_m: float | None = 0.3
    estimate_rotation_rmse_deg: float | None = 0.5
    min_improvement_factor: float | None = 5.0
    publish_rate_tolerance: float | None = 0.05
    keyframe_latency_p99_ms: float | None = 150.0

    def __post_init__(self) -> None:
        for name in (
            "estimate_translation_rmse_m",
            "estimate_rotation_rmse_deg",
            "min_improvement_factor",
            "publish_rate_tolerance",
            "keyframe_latency_p99_ms",
        ):
            v = getattr(self, name)
            if v is not None and not (v == v and 0.0 < v < 1e6):
                raise ValidationError(f"goal {name} must be positive, got {v}")


@dataclass(frozen=True)
class Scenario:
    """One fully resolved scenario. ``errors.drift_reach_s`` is the flight's duration unless the file sets it."""

    name: str
    source: str
    description: str
    turbine: TurbineModel
    plan_options: PlanOptions
    flight: FlightOptions
    camera: CameraSpec
    errors: ErrorConfig
    seed: int
    view_gaps: tuple[ScenarioViewGap, ...]
    goals: Goals
    #: the ``[errors]`` profile ``errors`` was built from (``sitl.gps_imu_error.PROFILES``)
    error_profile: str = "benign"

    @cached_property
    def plan(self) -> InspectionPlan:
        return plan_inspection(self.turbine, self.plan_options)

    @cached_property
    def _trajectory(self) -> Trajectory:
        return build_trajectory(self.plan, self.flight, self.camera.mount)

    def trajectory(self) -> Trajectory:
        """The ground-truth flight (yaw-away gaps applied); built once, a pure function of time."""
        return self._trajectory

    def error_model(self) -> ErrorModel:
        t = self.turbine
        return ErrorModel(self.errors, self.seed, tower=(t.base_ned_m, t.tower_height_m))

    def surveyed_turbine(self) -> TurbineModel:
        """The turbine as the operator knows it (what the companion is given): the true one moved by the
        error model's survey error (``survey_h_m``, ``survey_v_m``, ``survey_yaw_deg``; none in ``benign``).
        The renderer and the flight use the true :attr:`turbine`."""
        e = self.error_model().survey()
        t = self.turbine
        base = tuple(float(a + b) for a, b in zip(t.base_ned_m, e.base_ned_m, strict=True))
        return replace(t, base_ned_m=base, nacelle_yaw_deg=t.nacelle_yaw_deg + e.nacelle_yaw_deg)  # type: ignore[arg-type]

    def scoring_trajectory(self) -> Trajectory:
        """The ground truth to score the telemetry and the estimates against: the true flight in the frame of
        the surveyed tower the companion is given (:class:`TurbineFrameTrajectory`, shifted by the survey's
        position error), since what the drone needs, and what the images can tell, is its pose relative to the
        turbine. The nacelle yaw's survey error does not move that frame: the tower stands where it stands,
        and a rotor turned a few degrees from the one the companion is given is a model error the estimator
        must bear (or estimate), not a reason to score it elsewhere. Without a survey error (the ``benign``
        profile) it is :meth:`trajectory` itself."""
        e = self.error_model().survey()
        if e.base_ned_m == (0.0, 0.0, 0.0):
            return self.trajectory()
        return TurbineFrameTrajectory(
            self.trajectory(), np.asarray(self.turbine.base_ned_m), np.asarray(e.base_ned_m), 0.0
        )

    @property
    def duration_usec(self) -> int:
        return self.trajectory().duration_usec

    def camera_blank_at(self, time_usec: int) -> bool:
        """True while a ``blank`` view gap hides the turbine from the camera."""
        return any(g.mode is GapMode.BLANK and g.contains(time_usec) for g in self.view_gaps)

    def in_view_gap(self, time_usec: int) -> bool:
        """True inside any view gap (either mode)."""
        return any(g.contains(time_usec) for g in self.view_gaps)


def scenario_names() -> list[str]:
    """The packaged scenarios."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def resolve_scenario_path(name_or_path: str | Path) -> Path:
    """A packaged scenario's file for a bare name (no folder, no ``.toml``), else the path as given."""
    p = Path(name_or_path)
    if p.suffix != ".toml" and p.parent == Path(".") and not p.exists():
        packaged = SCENARIO_DIR / f"{p.name}.toml"
        if packaged.is_file():
            return packaged
        raise ConfigError(f"{p}: no such scenario file or packaged scenario ({', '.join(scenario_names())})")
    return p


def _parse_errors(et: Table, profile_override: str | None) -> tuple[ErrorConfig, str, set[str]]:
    """The ``[errors]`` table: ``profile`` (default ``benign``), keys that apply to any profile, and
    ``[errors.PROFILE]`` sub-tables whose keys apply only when that profile is selected. ``profile_override``
    (``sitl fly --errors``) replaces the file's profile. Returns the config, the profile and the keys set."""
    head, common = et.split({"profile", *PROFILES})
    profile = head.get("profile", str, "benign")
    if profile not in PROFILES:
        raise head.error("profile", f"must be one of {', '.join(PROFILES)}, got {profile!r}")
    if profile_override is not None:
        if profile_override not in PROFILES:
            raise ConfigError(f"--errors must be one of {', '.join(PROFILES)}, got {profile_override!r}")
        profile = profile_override
    overrides: dict[str, object] = {}
    for name in ("", *PROFILES):
        table = common if name == "" else head.sub(name)
        parsed = parse_dataclass(ErrorConfig, table)  # every sub-table is validated, selected or not
        if name in ("", profile):
            overrides.update({k: getattr(parsed, k) for k in table.keys()})  # noqa: SIM118
    try:
        return profile_config(profile, **overrides), profile, set(overrides)
    except ValidationError as exc:
        raise ConfigError(f"{et.source}: [errors] {exc}") from None


def load_scenario(name_or_path: str | Path, errors: str | None = None) -> Scenario:
    """Load and validate a scenario file (or a packaged scenario by name); ``errors``: an error profile
    replacing the file's ``[errors] profile``."""
    path = resolve_scenario_path(name_or_path)
    root = Table(read_toml(path), str(path))
    base_dir = path.resolve().parent
    sc = root.sub("scenario", required=True)
    name = sc.get("name", str, path.stem)
    description = sc.get("description", str, "")
    seed = sc.integer("seed", 0, lo=0, hi=2**32 - 1)
    duration_s = sc.number("duration_s", None) if sc.has("duration_s") else None

    # turbine: inline [turbine] table, or scenario.turbine_file (a path relative to the scenario, or an example)
    if sc.has("turbine_file") and root.has("turbine"):
        raise sc.error("turbine_file", "give either scenario.turbine_file or a [turbine] table, not both")
    if sc.has("turbine_file"):
        ref = sc.get("turbine_file", str)
        tpath = ref if ref in TURBINE_EXAMPLES else str(Path(ref) if Path(ref).is_absolute() else base_dir / ref)
        turbine = load_turbine(tpath)
    else:
        turbine = parse_turbine(root.sub("turbine", required=True))
    sc.check_unknown()

    plan_options = parse_dataclass(PlanOptions, root.sub("plan"))

    ft = root.sub("flight")
    if ft.has("duration_s") or ft.has("view_gaps"):
        bad = "duration_s" if ft.has("duration_s") else "view_gaps"
        raise ft.error(bad, "set duration_s in [scenario] and gaps as [[view_gaps]] tables")
    flight = parse_dataclass(FlightOptions, ft)

    ct = root.sub("camera")
    fps = ct.number("fps", 15.0, lo=0.5, hi=240.0)
    mt = ct.sub("mount")
    mount = parse_dataclass(CameraMount, mt) if ct.has("mount") else DEFAULT_MOUNT
    if not ct.has("width_px") and not ct.has("calibration_file"):
        intrinsics = DEFAULT_INTRINSICS
    else:
        intrinsics = parse_camera_table(ct, base_dir)
    ct.check_unknown()
    camera = CameraSpec(intrinsics, fps, mount)

    gaps: list[ScenarioViewGap] = []
    raw_gaps = root.get("view_gaps", list, [])
    for i, g in enumerate(raw_gaps):
        if not isinstance(g, dict):
            raise root.error("view_gaps", f"entry {i} must be a table ([[view_gaps]])")
        gaps.append(parse_dataclass(ScenarioViewGap, Table(g, str(path), f"view_gaps[{i}].")))
    for a, b in zip(sorted(gaps, key=lambda g: g.start_s)[:-1], sorted(gaps, key=lambda g: g.start_s)[1:], strict=True):
        if b.start_s < a.end_s:
            raise root.error("view_gaps", f"windows overlap ({a.start_s}-{a.end_s} s and {b.start_s}-{b.end_s} s)")

    yaw_gaps = tuple(
        ViewGap(g.start_s, g.end_s, g.yaw_offset_deg, g.ramp_s) for g in gaps if g.mode is GapMode.YAW_AWAY
    )
    try:
        flight = replace(flight, duration_s=duration_s, view_gaps=yaw_gaps)
    except ValidationError as exc:
        raise ConfigError(f"{path}: scenario.duration_s: {exc}") from None
    try:
        traj = build_trajectory(plan_inspection(turbine, plan_options), flight, mount)
    except ValidationError as exc:
        raise ConfigError(f"{path}: [plan] {exc}") from None
    flight_s = traj.duration_usec / 1e6
    for i, g in enumerate(gaps):
        if g.end_s > flight_s:
            raise root.error("view_gaps", f"entry {i} ends at {g.end_s} s, after the flight ({flight_s:.1f} s)")

    et = root.sub("errors")
    error_config, profile, error_keys = _parse_errors(et, errors)
    if "drift_reach_s" not in error_keys:
        try:
            error_config = replace(error_config, drift_reach_s=flight_s)
        except ValidationError as exc:
            raise ConfigError(f"{path}: [errors] {exc}") from None
    goals = parse_dataclass(Goals, root.sub("goals"))
    root.check_unknown()
    scenario = Scenario(
        name,
        str(path),
        description,
        turbine,
        plan_options,
        flight,
        camera,
        error_config,
        seed,
        tuple(gaps),
        goals,
        profile,
    )
    log.debug("scenario %s: %.1f s flight over %.0f m", name, flight_s, traj.length_m)
    return scenario
