"""Inspection plan geometry and camera coverage."""

from __future__ import annotations

import numpy as np
import pytest

from companion.core.camera import CameraIntrinsics
from companion.core.frames import CameraMount, euler_rpy_from_rotation
from companion.core.heatmaps import project_skeleton
from companion.core.skeleton import LINES, TurbineModel
from companion.errors import ValidationError
from sitl.inspection_plan import (
    PlanOptions,
    SegmentKind,
    body_rotation_towards,
    plan_inspection,
    sample_keyframe_poses,
)

# The rotor parked in "inverted Y" (one blade pointing down), as for an inspection.
TURBINE = TurbineModel(base_ned_m=(60.0, 20.0, 0.0), nacelle_yaw_deg=200.0, rotor_phase_deg=60.0)
CAM = CameraIntrinsics.from_fov(640, 480, 90.0)


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = b - a
    s = np.clip(((p - a) @ d) / (d @ d), 0.0, 1.0)
    return np.linalg.norm(p - (a + s[:, None] * d), axis=1)


def _lines_in_view(turbine: TurbineModel, mount: CameraMount, options: PlanOptions | None = None) -> np.ndarray:
    sk = turbine.skeleton()
    poses = sample_keyframe_poses(turbine, 0.75, options, mount)
    return np.array(
        [sum(seg is not None for seg in project_skeleton(CAM, T @ mount.T_body_cam, sk).lines_uv_px) for T in poses]
    )


def test_plan_segments_start_and_end_on_the_ground_at_the_start_point() -> None:
    plan = plan_inspection(TURBINE, PlanOptions())
    names = plan.segment_names()
    assert names[0] == "takeoff" and names[-1] == "landing"
    for k in (1, 2, 3):
        assert f"blade_{k}_out" in names and f"blade_{k}_in" in names
    kinds = {s.kind for s in plan.segments}
    assert kinds == set(SegmentKind)
    np.testing.assert_allclose(plan.segments[-1].points_ned_m[-1], plan.start_ned_m)
    assert plan.start_ned_m[2] == pytest.approx(TURBINE.base_ned_m[2])
    # consecutive segments join exactly
    for a, b in zip(plan.segments[:-1], plan.segments[1:], strict=True):
        np.testing.assert_allclose(a.points_ned_m[-1], b.points_ned_m[0])
    assert 400.0 < plan.length_m < 700.0


@pytest.mark.parametrize("climb_azimuth_deg", [0.0, 45.0])
def test_plan_keeps_clear_of_the_structure_and_passes_the_blades_at_standoff(climb_azimuth_deg: float) -> None:
    opts = PlanOptions(standoff_m=15.0, climb_azimuth_deg=climb_azimuth_deg)
    plan = plan_inspection(TURBINE, opts)
    smp = plan.sample(0.5)
    pts = TURBINE.skeleton().points_ned_m
    clearance = np.min([_segment_distance(smp.pos_ned_m, pts[i], pts[j]) for i, j in LINES], axis=0)
    assert clearance.min() > 0.7 * opts.standoff_m
    hub, axis = pts[2], TURBINE.rotor_axis_ned
    for seg in plan.segments:
        if seg.kind in (SegmentKind.BLADE_PASS, SegmentKind.TOWER_CLIMB):
            # in front of the rotor plane by the stand-off distance (where the rotor disc reaches)
            p = seg.points_ned_m[seg.points_ned_m[:, 2] - hub[2] <= TURBINE.blade_length_m]
            assert len(p) > 0
            assert np.all((p - hub) @ axis >= opts.standoff_m - 1e-6), seg.name
        if seg.kind is SegmentKind.BLADE_PASS:
            k = int(seg.name.split("_")[1])
            u = (pts[2 + k] - hub) / TURBINE.blade_length_m
            st = (seg.look_at_ned_m - hub) @ u
            assert np.all(st >= 0.0) and np.all(st <= TURBINE.blade_length_m + opts.blade_tip_margin_m)
            # the pass covers the blade from root to past the tip
            s = (seg.points_ned_m - hub) @ u
            assert s.min() <= opts.blade_root_offset_m + 1e-6 and s.max() >= TURBINE.blade_length_m


def test_tower_climb_is_flown_at_its_azimuth_around_the_tower() -> None:
    base = TURBINE.skeleton().points_ned_m[0]
    axis_h = TURBINE.rotor_axis_ned * [1.0, 1.0, 0.0]
    axis_h /= np.linalg.norm(axis_h)
    for az in (-30.0, 0.0, 45.0):
        climb = next(
            s for s in plan_inspection(TURBINE, PlanOptions(climb_azimuth_deg=az)).segments
            if s.kind is SegmentKind.TOWER_CLIMB
        )
        d = climb.points_ned_m[-1, :2] - base[:2]
        # clockwise seen from above (NED: x north, y east) is positive
        ang = np.degrees(np.arctan2(axis_h[0] * d[1] - axis_h[1] * d[0], axis_h[:2] @ d))
        assert ang == pytest.approx(az, abs=1e-6)
        # the camera still looks at the tower at the drone's altitude
        np.testing.assert_allclose(climb.look_at_ned_m[:, :2], np.repeat(base[None, :2], len(climb.look_at_ned_m), 0))


def test_keyframes_are_level_spaced_and_see_the_turbine() -> None:
    mount = CameraMount(pitch_deg=15.0)
    opts = PlanOptions(max_body_pitch_deg=10.0)
    poses = sample_keyframe_poses(TURBINE, 0.75, opts, mount)
    t = np.array([p.t for p in poses])
    steps = np.linalg.norm(np.diff(t, axis=0), axis=1)
    assert steps.max() <= 0.75 + 1e-9 and np.median(steps) > 0.7
    rpy = np.degrees(np.array([euler_rpy_from_rotation(p.R) for p in poses]))
    assert np.abs(rpy[:, 0]).max() < 1e-6
    assert np.abs(rpy[:, 1]).max() <= 10.0 + 1e-6
    n_lines = _lines_in_view(TURBINE, mount, opts)
    assert np.mean(n_lines >= 2) >= 0.90
    assert np.all(n_lines[len(n_lines) // 5 : -len(n_lines) // 5] >= 1)  # the inspection proper never loses it


def test_default_mount_without_pitch_still_covers_the_turbine() -> None:
    n_lines = _lines_in_view(TURBINE, CameraMount())
    assert np.mean(n_lines >= 2) >= 0.90


def test_camera_faces_the_target() -> None:
    mount = CameraMount(pitch_deg=20.0)
    eye, target = np.array([10.0, 5.0, -30.0]), np.array([40.0, 25.0, -45.0])
    R = body_rotation_towards(eye, target, mount, max_body_pitch_deg=10.0)
    optical = R @ mount.T_body_cam.R[:, 2]
    want = (target - eye) / np.linalg.norm(target - eye)
    # the angle by atan2 (arccos cannot resolve below ~1e-6 deg); elevation 22.6 = 20 mount + 2.6 body
    assert np.degrees(np.arctan2(np.linalg.norm(np.cross(optical, want)), optical @ want)) < 1e-6
    # far above: pitch saturates, the camera still points at the target's azimuth
    R2 = body_rotation_towards(eye, eye + [1.0, 1.0, -50.0], mount, max_body_pitch_deg=10.0)
    assert np.degrees(euler_rpy_from_rotation(R2))[1] == pytest.approx(10.0)
    assert np.degrees(euler_rpy_from_rotation(R2))[2] == pytest.approx(45.0)


def test_plan_works_for_other_turbines_and_options() -> None:
    big = TurbineModel(
        base_ned_m=(-100.0, 50.0, 0.0),
        tower_height_m=110.0,
        blade_length_m=80.0,
        hub_overhang_m=8.0,
        nacelle_yaw_deg=-35.0,
        rotor_phase_deg=60.0,
    )
    opts = PlanOptions(standoff_m=20.0, blades=(2,), start_ned_m=(0.0, 0.0, 0.0), hub_arc_deg=60.0)
    plan = plan_inspection(big, opts)
    assert plan.segment_names().count("blade_2_out") == 1 and "blade_1_out" not in plan.segment_names()
    np.testing.assert_allclose(plan.start_ned_m, [0.0, 0.0, 0.0])
    assert np.all(np.isfinite(plan.sample(1.0).pos_ned_m))


@pytest.mark.parametrize(
    "kwargs",
    [
        {"standoff_m": 1.0},
        {"blades": (1, 1)},
        {"blades": (4,)},
        {"blades": ()},
        {"max_body_pitch_deg": float("nan")},
        {"root_in_view_deg": 0.0},
        {"climb_azimuth_deg": 75.0},
        {"start_ned_m": (1.0, 2.0)},
    ],
)
def test_bad_options_are_rejected(kwargs: dict[str, object]) -> None:
    with pytest.raises(ValidationError):
        PlanOptions(**kwargs)  # type: ignore[arg-type]


def test_start_at_the_tower_is_rejected() -> None:
    with pytest.raises(ValidationError, match="tower"):
        plan_inspection(TURBINE, PlanOptions(start_ned_m=(61.0, 20.0, 0.0)))
