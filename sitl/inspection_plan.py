"""An inspection plan around one turbine: named segments of waypoints (NED) with a look-at target each.

The plan is pure geometry (no timing; :mod:`sitl.flight` turns it into a smooth trajectory):

1. ``takeoff``: vertical climb from the start point (on the ground) to ``takeoff_altitude_m``.
2. ``approach``: straight flight to the foot of the tower climb.
3. ``tower_climb``: up the front of the tower, in front of the rotor plane so the drone clears the
   blades by at least ``standoff_m``; the camera faces the tower at the drone's altitude.
4. ``blade_<k>_out`` / ``blade_<k>_tip`` / ``blade_<k>_in`` for each blade: out from the root to past the tip
   at ``standoff_m`` in front of the rotor plane, offset ``blade_side_offset_m`` to one side of the blade,
   across the tip, and back on the other side. The camera looks at the blade; with ``root_in_view_deg`` set,
   the look-at point slides along the blade towards the hub just enough that the hub stays within that
   angle of the optical axis (the estimator needs more than one skeleton line in view).
5. ``hub_survey``: a horizontal arc at hub height around the hub, in front of the rotor, looking at the hub.
6. ``return`` and ``landing``: back above the start point, looking at the hub, and down.

Transfers between these (``to_blade_<k>``, ``to_hub_survey``) are segments too.

Attitude (:func:`body_rotation_towards`): a multirotor keeps nearly level and yaws to look. Body roll is 0;
body pitch is the elevation the camera needs minus the mount's pitch, limited to ``max_body_pitch_deg``
(default 10 deg). Targets far above or below are therefore handled by the camera mount's pitch (the shipped
scenarios use a fixed mount pitched up; see ``sitl/scenarios/README.md``) and, beyond the limit, the target
simply sits off the image centre.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from enum import Enum

import numpy as np
from numpy.typing import NDArray

from companion.core.frames import CameraMount, FloatArray, Pose, rotation_from_euler_rpy
from companion.core.skeleton import TurbineModel
from companion.errors import ValidationError, require_finite

log = logging.getLogger(__name__)

_WORLD_UP = np.array([0.0, 0.0, -1.0])


class SegmentKind(Enum):
    TAKEOFF = "takeoff"
    APPROACH = "approach"
    TOWER_CLIMB = "tower_climb"
    TRANSFER = "transfer"
    BLADE_PASS = "blade_pass"
    HUB_SURVEY = "hub_survey"
    RETURN = "return"
    LANDING = "landing"


@dataclass(frozen=True)
class PlanOptions:
    """How to fly the inspection (metres, degrees).

    ``start_ned_m``: take-off point on the ground (world NED); None = in front of the rotor,
    ``start_distance_m`` beyond the foot of the tower climb.
    ``standoff_m``: minimum distance kept from the rotor plane (blades, hub) during the inspection.
    ``blades``: which blades to inspect (1..3, in the skeleton's tip order), in this order.
    ``climb_azimuth_deg``: the tower climb is flown this far around the tower from the rotor axis (positive
    clockwise seen from above), still clearing the rotor disc by ``standoff_m``; seen from the side, the
    tower and a blade hanging in front of it no longer fall on one image column (0: straight in front).
    ``root_in_view_deg``: during blade passes keep the hub within this angle of the optical axis (None: look
    straight at the blade beside the drone). ``max_body_pitch_deg``: limit on the body pitch used to aim the
    camera (roll is always 0).
    """

    standoff_m: float = 15.0
    start_ned_m: tuple[float, float, float] | None = None
    start_distance_m: float = 30.0
    takeoff_altitude_m: float = 8.0
    tower_start_altitude_m: float = 10.0
    climb_azimuth_deg: float = 0.0
    blades: tuple[int, ...] = (1, 2, 3)
    blade_root_offset_m: float = 4.0
    blade_tip_margin_m: float = 2.0
    blade_side_offset_m: float = 3.0
    root_in_view_deg: float | None = 20.0
    hub_arc_deg: float = 100.0
    hub_survey_radius_m: float | None = None
    max_body_pitch_deg: float = 10.0
    arc_step_deg: float = 2.0

    def __post_init__(self) -> None:
        scalars = [
            self.standoff_m,
            self.start_distance_m,
            self.takeoff_altitude_m,
            self.tower_start_altitude_m,
            self.climb_azimuth_deg,
            self.blade_root_offset_m,
            self.blade_tip_margin_m,
            self.blade_side_offset_m,
            self.hub_arc_deg,
            self.max_body_pitch_deg,
            self.arc_step_deg,
        ]
        require_finite("plan options", scalars)
        if self.start_ned_m is not None:
            require_finite("plan start_ned_m", self.start_ned_m)
            if len(self.start_ned_m) != 3:
                raise ValidationError(f"plan start_ned_m must have 3 values, got {self.start_ned_m!r}")
        checks = [
            ("standoff_m", self.standoff_m, 3.0, 100.0),
            ("start_distance_m", self.start_distance_m, 0.0, 2000.0),
            ("takeoff_altitude_m", self.takeoff_altitude_m, 1.0, 300.0),
            ("tower_start_altitude_m", self.tower_start_altitude_m, 1.0, 300.0),
            ("climb_azimuth_deg", self.climb_azimuth_deg, -60.0, 60.0),
            ("blade_root_offset_m", self.blade_root_offset_m, 0.0, 50.0),
            ("blade_tip_margin_m", self.blade_tip_margin_m, -20.0, 50.0),
            ("blade_side_offset_m", self.blade_side_offset_m, 0.0, 30.0),
            ("hub_arc_deg", self.hub_arc_deg, 0.0, 160.0),
            ("max_body_pitch_deg", self.max_body_pitch_deg, 0.0, 45.0),
            ("arc_step_deg", self.arc_step_deg, 0.1, 30.0),
        ]
        for name, v, lo, hi in checks:
            if not lo <= v <= hi:
                raise ValidationError(f"plan {name} must be within [{lo}, {hi}], got {v}")
        if self.root_in_view_deg is not None and not 1.0 <= self.root_in_view_deg <= 80.0:
            raise ValidationError(f"plan root_in_view_deg must be within [1, 80], got {self.root_in_view_deg}")
        if self.hub_survey_radius_m is not None and not 3.0 <= self.hub_survey_radius_m <= 200.0:
            raise ValidationError(f"plan hub_survey_radius_m must be within [3, 200], got {self.hub_survey_radius_m}")
        if not self.blades or any(b not in (1, 2, 3) for b in self.blades) or len(set(self.blades)) != len(
            self.blades
        ):
            raise ValidationError(f"plan blades must be distinct values among 1, 2, 3, got {self.blades!r}")


@dataclass(frozen=True)
class PlanSegment:
    """One named piece of the plan: a polyline of waypoints with a look-at target at each.

    ``points_ned_m`` (N, 3), N >= 2; ``look_at_ned_m`` (N, 3); both interpolate linearly between waypoints.
    """

    name: str
    kind: SegmentKind
    points_ned_m: FloatArray
    look_at_ned_m: FloatArray

    def __post_init__(self) -> None:
        p = np.asarray(self.points_ned_m, dtype=np.float64)
        g = np.asarray(self.look_at_ned_m, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3 or len(p) < 2 or g.shape != p.shape:
            raise ValidationError(
                f"plan segment {self.name!r}: points and look-at targets must be (N>=2, 3), got {p.shape}, {g.shape}"
            )
        require_finite(f"plan segment {self.name!r} points", p)
        require_finite(f"plan segment {self.name!r} look-at", g)
        p.setflags(write=False)
        g.setflags(write=False)
        object.__setattr__(self, "points_ned_m", p)
        object.__setattr__(self, "look_at_ned_m", g)

    @property
    def length_m(self) -> float:
        return float(np.sum(np.linalg.norm(np.diff(self.points_ned_m, axis=0), axis=1)))


@dataclass(frozen=True)
class PlanSamples:
    """The plan resampled along its path.

    ``pos_ned_m`` (N, 3), ``look_at_ned_m`` (N, 3), ``segment_index`` (N,) into ``plan.segments``,
    ``s_m`` (N,) distance along the path from the start.
    """

    pos_ned_m: FloatArray
    look_at_ned_m: FloatArray
    segment_index: NDArray[np.int64]
    s_m: FloatArray


@dataclass(frozen=True)
class InspectionPlan:
    """The segments in flight order; consecutive segments share their joint waypoint."""

    turbine: TurbineModel
    options: PlanOptions
    segments: tuple[PlanSegment, ...] = field(default_factory=tuple)

    @property
    def length_m(self) -> float:
        return sum(s.length_m for s in self.segments)

    @property
    def start_ned_m(self) -> FloatArray:
        return self.segments[0].points_ned_m[0].copy()

    def segment_names(self) -> list[str]:
        return [s.name for s in self.segments]

    def waypoints(self) -> tuple[FloatArray, FloatArray, NDArray[np.int64]]:
        """All waypoints in order, joints once: ``(pos (M, 3), look_at (M, 3), segment_index (M,))``.

        A joint belongs to the segment that ends there (the first point to the first segment).
        """
        pos, tgt, idx = [], [], []
        for i, seg in enumerate(self.segments):
            first = 0 if i == 0 else 1
            pos.append(seg.points_ned_m[first:])
            tgt.append(seg.look_at_ned_m[first:])
            idx.append(np.full(len(seg.points_ned_m) - first, i, dtype=np.int64))
        return np.concatenate(pos), np.concatenate(tgt), np.concatenate(idx)

    def sample(self, spacing_m: float) -> PlanSamples:
        """Points every ``spacing_m`` along the path (the last waypoint always included)."""
        if not 0.01 <= spacing_m <= 1000.0:
            raise ValidationError(f"spacing_m must be within [0.01, 1000], got {spacing_m}")
        pos, tgt, idx = self.waypoints()
        seg_len = np.linalg.norm(np.diff(pos, axis=0), axis=1)
        keep = np.concatenate([[True], seg_len > 1e-9])
        pos, tgt, idx = pos[keep], tgt[keep], idx[keep]
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pos, axis=0), axis=1))])
        total = float(cum[-1])
        s = np.arange(0.0, total, spacing_m)
        if total - s[-1] > 1e-6:
            s = np.append(s, total)
        p = np.stack([np.interp(s, cum, pos[:, k]) for k in range(3)], axis=1)
        g = np.stack([np.interp(s, cum, tgt[:, k]) for k in range(3)], axis=1)
        j = np.clip(np.searchsorted(cum, s, side="right"), 1, len(cum) - 1)
        return PlanSamples(p, g, idx[j], s)


# ---- attitude ---------------------------------------------------------------------------------------
def body_yaw_pitch_towards(
    eye_ned_m: FloatArray, target_ned_m: FloatArray, mount: CameraMount, max_body_pitch_deg: float
) -> tuple[FloatArray, FloatArray]:
    """Body yaw and pitch (radians, arrays (N,)) that point the camera at the targets; roll is 0.

    ``eye_ned_m``/``target_ned_m`` (N, 3) or (3,). Yaw = target azimuth minus the mount's yaw; pitch = target
    elevation minus the mount's pitch, clipped to +-``max_body_pitch_deg`` (exact for a mount without yaw,
    a close approximation otherwise). A target straight above or below keeps yaw 0.
    """
    d = np.atleast_2d(np.asarray(target_ned_m, dtype=np.float64) - np.asarray(eye_ned_m, dtype=np.float64))
    horiz = np.hypot(d[:, 0], d[:, 1])
    yaw = np.arctan2(d[:, 1], d[:, 0]) - np.radians(mount.yaw_deg)
    yaw = np.where(horiz > 1e-9, yaw, 0.0)
    elev = np.arctan2(-d[:, 2], horiz)
    lim = np.radians(max_body_pitch_deg)
    pitch = np.clip(elev - np.radians(mount.pitch_deg), -lim, lim)
    return yaw, pitch


def body_rotation_towards(
    eye_ned_m: FloatArray, target_ned_m: FloatArray, mount: CameraMount, max_body_pitch_deg: float
) -> FloatArray:
    """``R_world_body`` (3, 3) aiming the camera at ``target`` (see :func:`body_yaw_pitch_towards`)."""
    yaw, pitch = body_yaw_pitch_towards(eye_ned_m, target_ned_m, mount, max_body_pitch_deg)
    return rotation_from_euler_rpy(0.0, float(pitch[0]), float(yaw[0]))


# ---- plan -------------------------------------------------------------------------------------------
def _horizontal(v: FloatArray) -> FloatArray:
    h = np.array([v[0], v[1], 0.0])
    n = np.linalg.norm(h)
    if n < 1e-9:
        raise ValidationError("rotor axis is vertical: cannot plan an inspection")
    return h / n


def _line(p0: FloatArray, p1: FloatArray, g0: FloatArray, g1: FloatArray) -> tuple[FloatArray, FloatArray]:
    return np.stack([p0, p1]), np.stack([g0, g1])


def _blade_pass(
    hub: FloatArray,
    u: FloatArray,
    axis: FloatArray,
    s0: float,
    s1: float,
    standoff: float,
    lateral: FloatArray,
    root_in_view_deg: float | None,
    step_m: float = 1.0,
) -> tuple[FloatArray, FloatArray]:
    """Waypoints from blade station ``s0`` to ``s1`` (m from the hub) and the look-at point on the blade."""
    n = max(2, int(np.ceil(abs(s1 - s0) / step_m)) + 1)
    s = np.linspace(s0, s1, n)
    pos = hub[None, :] + s[:, None] * u[None, :] + standoff * axis[None, :] + lateral[None, :]
    if root_in_view_deg is None:
        st = s
    else:
        d = max(standoff, 1e-3)
        alpha = np.maximum(0.0, np.arctan2(np.maximum(s, 0.0), d) - np.radians(root_in_view_deg))
        st = np.maximum(s - d * np.tan(alpha), 0.0)
    tgt = hub[None, :] + st[:, None] * u[None, :]
    return pos, tgt


def plan_inspection(turbine: TurbineModel, options: PlanOptions | None = None) -> InspectionPlan:
    """The inspection plan for ``turbine`` (see the module docstring for the segments)."""
    o = options or PlanOptions()
    sk = turbine.skeleton()
    base, top, hub = sk.points_ned_m[0], sk.points_ned_m[1], sk.points_ned_m[2]
    tips = sk.points_ned_m[3:]
    axis = turbine.rotor_axis_ned
    axis_h = _horizontal(axis)
    L = turbine.blade_length_m
    tilt = np.radians(turbine.rotor_tilt_deg)

    # Tower climb radius from the tower axis: in front of the rotor plane by >= standoff everywhere on the disc
    # (along the rotor axis; at an azimuth the radius grows so that its component along the axis stays).
    r_climb = turbine.hub_overhang_m + (o.standoff_m + L * abs(np.sin(tilt))) / max(np.cos(tilt), 1e-3)
    az = np.radians(o.climb_azimuth_deg)
    side_h = np.cross(np.array([0.0, 0.0, 1.0]), axis_h)  # 90 deg clockwise from the rotor axis (seen from above)
    climb_dir = np.cos(az) * axis_h + np.sin(az) * side_h
    ground_z = float(base[2])
    climb_foot = base + (r_climb / np.cos(az)) * climb_dir + np.array([0.0, 0.0, -o.tower_start_altitude_m])
    climb_top = np.array([climb_foot[0], climb_foot[1], float(top[2])])
    if o.start_ned_m is None:
        start = base + (r_climb + o.start_distance_m) * axis_h
        start[2] = ground_z
    else:
        start = np.asarray(o.start_ned_m, dtype=np.float64)
    if np.hypot(*(start - base)[:2]) < 5.0:
        raise ValidationError("plan start_ned_m is within 5 m of the tower axis")
    above_start = start + np.array([0.0, 0.0, -o.takeoff_altitude_m])

    segs: list[PlanSegment] = []

    def add(name: str, kind: SegmentKind, pg: tuple[FloatArray, FloatArray]) -> None:
        p, g = pg
        if segs:  # join exactly with the previous segment's end
            p = p.copy()
            p[0] = segs[-1].points_ned_m[-1]
        segs.append(PlanSegment(name, kind, p, g))

    tower_at = lambda p: np.array([base[0], base[1], p[2]])  # noqa: E731 - tower point at p's altitude

    add("takeoff", SegmentKind.TAKEOFF, _line(start, above_start, hub, hub))
    add("approach", SegmentKind.APPROACH, _line(above_start, climb_foot, hub, tower_at(climb_foot)))
    n_climb = max(2, int(np.ceil(abs(climb_foot[2] - climb_top[2]) / 2.0)) + 1)
    climb = np.linspace(climb_foot, climb_top, n_climb)
    add("tower_climb", SegmentKind.TOWER_CLIMB, (climb, np.stack([tower_at(p) for p in climb])))

    s_root, s_tip = o.blade_root_offset_m, L + o.blade_tip_margin_m
    for k in o.blades:
        u = (tips[k - 1] - hub) / L
        w = np.cross(axis, u)
        w /= np.linalg.norm(w)
        lat = o.blade_side_offset_m * w
        out_p, out_g = _blade_pass(hub, u, axis, s_root, s_tip, o.standoff_m, lat, o.root_in_view_deg)
        in_p, in_g = _blade_pass(hub, u, axis, s_tip, s_root, o.standoff_m, -lat, o.root_in_view_deg)
        prev_end, prev_tgt = segs[-1].points_ned_m[-1], segs[-1].look_at_ned_m[-1]
        add(f"to_blade_{k}", SegmentKind.TRANSFER, _line(prev_end, out_p[0], prev_tgt, out_g[0]))
        add(f"blade_{k}_out", SegmentKind.BLADE_PASS, (out_p, out_g))
        add(f"blade_{k}_tip", SegmentKind.TRANSFER, _line(out_p[-1], in_p[0], out_g[-1], in_g[0]))
        add(f"blade_{k}_in", SegmentKind.BLADE_PASS, (in_p, in_g))

    radius = o.hub_survey_radius_m if o.hub_survey_radius_m is not None else o.standoff_m
    half = np.radians(o.hub_arc_deg) / 2.0
    n_arc = max(2, int(np.ceil(o.hub_arc_deg / o.arc_step_deg)) + 1)
    ang = np.linspace(-half, half, n_arc)
    arc = hub[None, :] + radius * (np.cos(ang)[:, None] * axis_h[None, :] + np.sin(ang)[:, None] * side_h[None, :])
    arc_g = np.repeat(hub[None, :], n_arc, axis=0)
    prev_end, prev_tgt = segs[-1].points_ned_m[-1], segs[-1].look_at_ned_m[-1]
    add("to_hub_survey", SegmentKind.TRANSFER, _line(prev_end, arc[0], prev_tgt, hub))
    add("hub_survey", SegmentKind.HUB_SURVEY, (arc, arc_g))
    add("return", SegmentKind.RETURN, _line(arc[-1], above_start, hub, hub))
    add("landing", SegmentKind.LANDING, _line(above_start, start, hub, hub))
    plan = InspectionPlan(turbine, o, tuple(segs))
    log.debug("inspection plan for %s: %d segments, %.0f m", turbine.name, len(segs), plan.length_m)
    return plan


def sample_keyframe_poses(
    turbine: TurbineModel,
    spacing_m: float = 0.75,
    options: PlanOptions | None = None,
    mount: CameraMount | None = None,
) -> list[Pose]:
    """``T_world_body`` keyframes every ``spacing_m`` along the inspection path.

    Attitude from :func:`body_yaw_pitch_towards` with ``mount`` (default ``CameraMount()``, pitch 0):
    roll 0, pitch within +-``options.max_body_pitch_deg``, yaw so the camera faces the look-at target.
    The camera pose of keyframe i is ``poses[i] @ mount.T_body_cam``.
    """
    o = options or PlanOptions()
    m = mount or CameraMount()
    plan = plan_inspection(turbine, o)
    smp = plan.sample(spacing_m)
    yaw, pitch = body_yaw_pitch_towards(smp.pos_ned_m, smp.look_at_ned_m, m, o.max_body_pitch_deg)
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("ZYX", np.stack([yaw, pitch, np.zeros_like(yaw)], axis=1)).as_matrix()
    return [Pose(R[i], smp.pos_ned_m[i]) for i in range(len(yaw))]
