"""Synthetic training data: inspection-like camera views of turbines and a COCO-keypoints dataset writer.

View sampling (:func:`sample_view`) imitates what an inspection drone sees: distances from ~8 m
(close partial views of the tower, a blade, the hub or nacelle) to ~250 m (the whole turbine), from
every side, at heights from near the ground to above the hub, looking at a point on the structure
with a random rotation offset (so parts leave the frame) and some roll. Turbine nacelle yaw and rotor
phase are randomised per image (:func:`randomize_turbine`); :func:`random_turbine` draws new sizes.

:func:`write_synthetic_dataset` renders ``n`` images with :func:`sitl.render.render` and writes
``DIR/images/*.jpg`` and ``DIR/annotations.json`` in the agreed COCO keypoints format (one annotation
per image; see the project brief), with the ``turbine_loc`` extension: ``lines_uv`` (the 5 visible,
near-plane-clipped line parts as polylines, COCO continuous coordinates, or null), ``T_world_cam``
(4x4), ``intrinsics`` ``{fx, fy, cx, cy, width, height, dist}``, ``view`` and ``blade_width_px`` (the widest
visible blade's apparent width, :func:`blade_width_px`; null when no blade shows). Keypoint and line coordinates are
COCO continuous (pixel centre of (i, j) at (i + 0.5, j + 0.5)); ``intrinsics`` are in this package's
:class:`~companion.core.camera.CameraIntrinsics` convention (pixel centres at integers), so
``CameraIntrinsics(width, height, fx, fy, cx, cy, dist)`` rebuilds the camera exactly.

Keypoint flags: ``v=2`` in the image and not hidden by a nearer surface; ``v=1`` in front of the
camera but outside the image or occluded (x, y given, possibly outside the image); ``v=0`` behind the
camera (no image position; x = y = 0). Each image is drawn from its own seed ``(seed, index)``, so a
dataset is identical for any number of worker processes.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, replace
from enum import Enum
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.core.camera import CameraIntrinsics, project_points
from companion.core.frames import CameraMount, FloatArray, Pose, look_at, so3_exp
from companion.core.heatmaps import ProjectedSkeleton, project_skeleton
from companion.core.skeleton import LINES, POINT_NAMES, TurbineAppearance, TurbineModel
from companion.errors import DataError, ValidationError
from companion.progress import progress
from sitl.appearance import SceneAppearance, SurfaceKind, sample_appearance
from sitl.close_views import CLOSE_RANGE_M, sample_close_pose
from sitl.inspection_plan import PlanOptions, sample_keyframe_poses
from sitl.render import Part, RenderResult, render

log = logging.getLogger(__name__)

#: COCO category of the agreed format.
COCO_CATEGORY: dict[str, Any] = {
    "id": 1,
    "name": "wind_turbine",
    "keypoints": list(POINT_NAMES),
    "skeleton": [[i + 1, j + 1] for i, j in LINES],
}

#: Closest the camera may come to a solid's surface when sampling views (metres).
MIN_CLEARANCE_M = 3.0
#: Lowest camera height above the ground (metres).
MIN_HEIGHT_M = 2.0


class ViewKind(Enum):
    """Whole turbine in view, a close partial view of one part, or a view from along an inspection flight."""

    WHOLE = "whole"
    PARTIAL = "partial"
    INSPECTION = "inspection"
    CLOSE = "close"  # 5-20 m along an inspection (sitl.close_views)


@dataclass(frozen=True)
class ViewSample:
    """A sampled camera pose and what it looks at (world NED metres)."""

    T_world_cam: Pose
    kind: ViewKind
    target_part: Part
    target_ned_m: tuple[float, float, float]
    distance_m: float


# ---- turbines ---------------------------------------------------------------------------------------
def example_turbines() -> dict[str, TurbineModel]:
    """The two example turbines (the shipped TOML files when present, else the same numbers in code)."""
    try:
        from companion.io.turbine_file import load_turbine

        return {"onshore": load_turbine("onshore"), "offshore": load_turbine("offshore")}
    except ImportError:  # pragma: no cover - the loader ships with the package
        onshore = TurbineModel(
            tower_height_m=78, blade_length_m=45, hub_overhang_m=4.5, hub_height_above_top_m=2, name="onshore-2mw"
        )
        offshore = TurbineModel(
            tower_height_m=106,
            blade_length_m=80,
            hub_overhang_m=8,
            hub_height_above_top_m=4,
            rotor_tilt_deg=6.0,
            name="offshore-8mw",
            appearance=TurbineAppearance(7.0, 4.5, 20.0, 8.0, 8.0, 6.0, 5.0, 0.9, (0.88, 0.90, 0.92)),
        )
        return {"onshore": onshore, "offshore": offshore}


def randomize_turbine(
    model: TurbineModel, rng: np.random.Generator, base_ned_m: tuple[float, float, float] | None = None
) -> TurbineModel:
    """The same turbine with a random nacelle yaw, rotor phase and (slightly) tilt."""
    return replace(
        model,
        nacelle_yaw_deg=float(rng.uniform(0.0, 360.0)),
        rotor_phase_deg=float(rng.uniform(0.0, 120.0)),
        rotor_tilt_deg=float(np.clip(model.rotor_tilt_deg + rng.normal(0.0, 1.0), 0.0, 10.0)),
        base_ned_m=model.base_ned_m if base_ned_m is None else base_ned_m,
    )


def random_turbine(
    rng: np.random.Generator,
    tower_range_m: tuple[float, float] = (60.0, 130.0),
    blade_range_m: tuple[float, float] = (35.0, 85.0),
    base_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> TurbineModel:
    """A turbine of random size with proportionate dimensions (at least 15 m blade-tip ground clearance)."""
    for _ in range(100):
        tower = float(rng.uniform(*tower_range_m))
        blade = float(rng.uniform(*blade_range_m))
        hub_above = 0.045 * blade * float(rng.uniform(0.8, 1.2))
        if tower + hub_above - blade >= 15.0:
            break
    else:
        raise ValidationError(f"no turbine with tower {tower_range_m} m and blades {blade_range_m} m clears the ground")
    s = lambda: float(rng.uniform(0.9, 1.12))  # noqa: E731 - a local jitter factor
    base_d = 0.055 * tower * s()
    app = TurbineAppearance(
        tower_base_diameter_m=base_d,
        tower_top_diameter_m=base_d * float(rng.uniform(0.55, 0.7)),
        nacelle_length_m=0.23 * blade * s(),
        nacelle_height_m=0.085 * blade * s(),
        nacelle_width_m=0.085 * blade * s(),
        hub_diameter_m=0.072 * blade * s(),
        blade_root_chord_m=0.068 * blade * s(),
        blade_tip_chord_m=0.012 * blade * s(),
        paint_rgb=(0.92, 0.93, 0.94),
    )
    return TurbineModel(
        base_ned_m=base_ned_m,
        tower_height_m=tower,
        hub_overhang_m=0.1 * blade * s(),
        hub_height_above_top_m=hub_above,
        nacelle_yaw_deg=float(rng.uniform(0.0, 360.0)),
        blade_length_m=blade,
        rotor_phase_deg=float(rng.uniform(0.0, 120.0)),
        rotor_tilt_deg=float(rng.uniform(3.0, 7.0)),
        name=f"random-{tower:.0f}m-{blade:.0f}m",
        appearance=app,
    )


# ---- cameras and views --------------------------------------------------------------------------------
def sample_intrinsics(
    rng: np.random.Generator, width_px: int, height_px: int, distortion_prob: float = 0.25
) -> CameraIntrinsics:
    """A plausible drone camera: 50-90 deg horizontal FOV, principal point near the centre, some with distortion."""
    cam = CameraIntrinsics.from_fov(width_px, height_px, float(rng.uniform(50.0, 90.0)))
    cx = cam.cx_px + float(rng.normal(0.0, 0.01 * width_px))
    cy = cam.cy_px + float(rng.normal(0.0, 0.01 * height_px))
    dist: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    if rng.random() < distortion_prob:
        # Radial distortion moving the image corner by -12 % (barrel) .. +4 % (pincushion): always
        # monotonic over the image, as a real lens is.
        r_corner2 = ((width_px / 2.0) ** 2 + (height_px / 2.0) ** 2) / cam.fx_px**2
        dist = (float(rng.uniform(-0.12, 0.04)) / r_corner2, 0.0, 0.0, 0.0, 0.0)
    return CameraIntrinsics(width_px, height_px, cam.fx_px, cam.fx_px, cx, cy, dist)


def _segment_distance(p: FloatArray, a: FloatArray, b: FloatArray) -> float:
    ab = b - a
    s = float(np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + s * ab)))


def clearance_m(model: TurbineModel, p: FloatArray) -> float:
    """Approximate distance (m) from a point to the turbine's surfaces (negative inside)."""
    ap = model.appearance
    pts = model.skeleton().points_ned_m
    base, top, hub = pts[0], pts[1], pts[2]
    d = _segment_distance(p, base, top) - ap.tower_base_diameter_m / 2.0
    nac_r = 0.5 * float(np.linalg.norm([ap.nacelle_length_m, ap.nacelle_width_m, ap.nacelle_height_m]))
    nac_c = top + (hub - top) * 0.5 - model.rotor_axis_ned * (ap.nacelle_length_m * 0.3)
    d = min(d, float(np.linalg.norm(p - nac_c)) - nac_r)
    d = min(d, float(np.linalg.norm(p - hub)) - ap.hub_diameter_m)
    for tip in pts[3:]:
        d = min(d, _segment_distance(p, hub, tip) - ap.blade_root_chord_m / 2.0)
    return d


def _hfov_vfov(cam: CameraIntrinsics) -> tuple[float, float]:
    return 2.0 * np.arctan(cam.width_px / (2.0 * cam.fx_px)), 2.0 * np.arctan(cam.height_px / (2.0 * cam.fy_px))


def sample_view(
    rng: np.random.Generator, model: TurbineModel, cam: CameraIntrinsics, kind: ViewKind | None = None
) -> ViewSample:
    """A camera pose an inspection drone could have around ``model`` (see module docstring).

    ``kind`` None picks whole (45 %) or partial (55 %) views.
    """
    if kind is None:
        kind = ViewKind.WHOLE if rng.random() < 0.45 else ViewKind.PARTIAL
    pts = model.skeleton().points_ned_m
    base, top, hub = pts[0], pts[1], pts[2]
    hub_h = float(base[2] - hub[2])
    up = np.array([0.0, 0.0, -1.0])
    hfov, vfov = _hfov_vfov(cam)
    for _ in range(200):
        if kind is ViewKind.WHOLE:
            part = Part.TOWER
            target = base + up * float(rng.uniform(0.3, 1.05)) * hub_h
            fit = (hub_h + model.blade_length_m) / (2.0 * np.tan(vfov / 2.0))
            dist = float(np.clip(fit * rng.uniform(0.8, 1.7), 40.0, 320.0))
        else:
            r = rng.random()
            if r < 0.3:
                part = Part.TOWER
                target = base + up * float(rng.uniform(0.0, 1.0)) * model.tower_height_m
            elif r < 0.75:
                part = Part.BLADE
                tip = pts[3 + int(rng.integers(3))]
                target = hub + (tip - hub) * float(rng.uniform(0.05, 1.0))
            elif r < 0.88:
                part = Part.HUB
                target = hub.copy()
            else:
                part = Part.NACELLE
                target = top + up * (0.5 * model.appearance.nacelle_height_m) - model.rotor_axis_ned * float(
                    rng.uniform(-0.3, 0.6) * model.appearance.nacelle_length_m
                )
            dist = float(np.exp(rng.uniform(np.log(8.0), np.log(80.0))))
        az = rng.uniform(0.0, 2.0 * np.pi)
        el = np.arcsin(rng.uniform(-0.75, 0.85))
        eye = target + dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), -np.sin(el)])
        height = float(base[2] - eye[2])
        if not MIN_HEIGHT_M <= height <= hub_h + model.blade_length_m + 40.0:
            continue
        if clearance_m(model, eye) < MIN_CLEARANCE_M:
            continue
        T = look_at(eye, target)
        # Aim off the target by up to ~35 % of the field of view, and roll a little.
        yaw_off = rng.uniform(-0.35, 0.35) * hfov
        pitch_off = rng.uniform(-0.35, 0.35) * vfov
        roll = np.radians(rng.normal(0.0, 6.0))
        R_off = so3_exp([0.0, yaw_off, 0.0]) @ so3_exp([pitch_off, 0.0, 0.0]) @ so3_exp([0.0, 0.0, roll])
        T = Pose(T.R @ R_off, T.t)
        return ViewSample(T, kind, part, (float(target[0]), float(target[1]), float(target[2])), dist)
    raise ValidationError(f"could not sample a clear {kind.value} view of turbine {model.name!r}")


def sample_inspection_view(
    rng: np.random.Generator, model: TurbineModel, standoff_range_m: tuple[float, float] = (10.0, 25.0)
) -> ViewSample:
    """A camera pose from along an inspection of ``model`` (:func:`sitl.inspection_plan.plan_inspection`).

    The plan's options are drawn at random (standoff ``standoff_range_m``, default 10-25 m, blade side offset
    1.5-5 m, tower climb 0-40 deg round from the rotor axis, blades in random order, the hub kept 12-35 deg from
    the optical axis during blade passes), and so is the camera mount (pitched up 0-25 deg). A random point of
    the path is taken and the camera aimed a little off the plan's look-at (up to 4 deg, plus a degree of roll),
    as a drone does. These are the views a flight brings, many of which the free-view sampler rarely draws: the
    blade hanging in front of the tower, close blade passes with the hub at the image edge, the hub survey.
    """
    opts = PlanOptions(
        standoff_m=float(rng.uniform(*standoff_range_m)),
        climb_azimuth_deg=float(rng.choice([0.0, 0.0, rng.uniform(-40.0, 40.0)])),
        blades=tuple(int(b) for b in rng.permutation([1, 2, 3])),
        blade_side_offset_m=float(rng.uniform(1.5, 5.0)),
        root_in_view_deg=float(rng.uniform(12.0, 35.0)),
        hub_arc_deg=float(rng.uniform(60.0, 140.0)),
    )
    mount = CameraMount(pitch_deg=float(rng.uniform(0.0, 25.0)))
    poses = sample_keyframe_poses(model, spacing_m=2.0, options=opts, mount=mount)
    T = poses[int(rng.integers(len(poses)))] @ mount.T_body_cam
    off = np.radians(rng.normal(0.0, 2.0, 3)) * np.array([1.0, 1.0, 0.5])
    T = Pose(T.R @ so3_exp(off), T.t)
    hub = model.skeleton().points_ned_m[2]
    hub_t = (float(hub[0]), float(hub[1]), float(hub[2]))
    return ViewSample(T, ViewKind.INSPECTION, Part.HUB, hub_t, float(np.linalg.norm(T.t - hub)))


# ---- annotations ----------------------------------------------------------------------------------------
def _point_margins_m(model: TurbineModel) -> NDArray[np.float64]:
    """How far in front of each skeleton point the turbine's own surface may lie and still 'show' it."""
    ap = model.appearance
    return np.array(
        [
            ap.tower_base_diameter_m,
            0.75 * max(ap.nacelle_length_m, ap.nacelle_width_m),
            1.2 * ap.hub_diameter_m,
            2.0 * ap.blade_tip_chord_m + 0.5,
            2.0 * ap.blade_tip_chord_m + 0.5,
            2.0 * ap.blade_tip_chord_m + 0.5,
        ]
    ) + 0.5


def keypoint_flags(
    proj: ProjectedSkeleton, depth_m: NDArray[np.float32], points_depth_m: FloatArray, margins_m: FloatArray
) -> NDArray[np.int64]:
    """COCO visibility flags (6,) from the projection and the rendered depth (see module docstring)."""
    v = np.zeros(6, dtype=np.int64)
    h, w = depth_m.shape
    for i in range(6):
        uv = proj.points_uv_px[i]
        if not np.all(np.isfinite(uv)):
            continue  # behind the camera: no image position
        v[i] = 1
        if proj.points_in_image[i]:
            col = int(np.clip(np.rint(uv[0]), 0, w - 1))
            row = int(np.clip(np.rint(uv[1]), 0, h - 1))
            if float(depth_m[row, col]) >= points_depth_m[i] - margins_m[i]:
                v[i] = 2
    return v


def coco_annotation(
    image_id: int,
    model: TurbineModel,
    cam: CameraIntrinsics,
    T_world_cam: Pose,
    result: RenderResult,
    instance: int = 1,
) -> dict[str, Any]:
    """The COCO keypoints annotation (with the ``turbine_loc`` extension) of one rendered turbine."""
    sk = model.skeleton()
    proj = project_skeleton(cam, T_world_cam, sk)
    pts_cam = T_world_cam.inverse().apply(sk.points_ned_m)
    v = keypoint_flags(proj, result.depth_m, pts_cam[:, 2], _point_margins_m(model))
    kps: list[float] = []
    for i in range(6):
        if v[i] == 0:
            kps += [0.0, 0.0, 0]
        else:
            kps += [round(float(proj.points_uv_px[i, 0]) + 0.5, 3), round(float(proj.points_uv_px[i, 1]) + 0.5, 3),
                    int(v[i])]
    mask = result.instance_mask == instance
    rows = np.nonzero(mask.any(axis=1))[0]
    cols = np.nonzero(mask.any(axis=0))[0]
    if len(rows):
        bbox = [float(cols[0]), float(rows[0]), float(cols[-1] - cols[0] + 1), float(rows[-1] - rows[0] + 1)]
    else:
        bbox = [0.0, 0.0, 0.0, 0.0]
    lines = [
        None if seg is None else [[round(float(p[0]) + 0.5, 3), round(float(p[1]) + 0.5, 3)] for p in seg]
        for seg in proj.lines_uv_px
    ]
    return {
        "id": image_id,
        "image_id": image_id,
        "category_id": 1,
        "keypoints": kps,
        "num_keypoints": int(np.count_nonzero(v)),
        "bbox": bbox,
        "area": float(np.count_nonzero(mask)),
        "iscrowd": 0,
        "turbine_loc": {
            "lines_uv": lines,
            "T_world_cam": T_world_cam.as_matrix().tolist(),
            "intrinsics": {
                "fx": cam.fx_px,
                "fy": cam.fy_px,
                "cx": cam.cx_px,
                "cy": cam.cy_px,
                "width": cam.width_px,
                "height": cam.height_px,
                "dist": list(cam.dist),
            },
        },
    }


# ---- one synthetic sample -------------------------------------------------------------------------------
@dataclass(frozen=True)
class SyntheticSample:
    """Everything about one synthetic image; ``turbines[0]`` is the labelled one."""

    turbines: tuple[TurbineModel, ...]
    cam: CameraIntrinsics
    view: ViewSample
    appearance: SceneAppearance


def sample_scene(
    rng: np.random.Generator,
    width_px: int,
    height_px: int,
    inspection_fraction: float = 0.0,
    close_fraction: float = 0.0,
    detailed: bool = False,
) -> SyntheticSample:
    """Draw a turbine (an example or a random size), a camera, a view, an appearance and maybe neighbours.

    ``inspection_fraction``: share of views taken from along an inspection flight
    (:func:`sample_inspection_view`) instead of the free-view sampler (:func:`sample_view`).
    ``close_fraction``: share of the remaining views taken at 5-20 m (:func:`sitl.close_views.sample_close_view`:
    blade passes, hub surveys, tower climbs, often cut by the border). ``detailed``: the detailed turbine style
    (:class:`sitl.appearance.TurbineStyle`). With both at their defaults the draws are those of earlier releases."""
    ex = example_turbines()
    r = rng.random()
    if r < 0.25:
        model = randomize_turbine(ex["onshore"], rng, (0.0, 0.0, 0.0))
        surface: SurfaceKind | None = SurfaceKind.LAND if rng.random() < 0.85 else SurfaceKind.SEA
    elif r < 0.5:
        model = randomize_turbine(ex["offshore"], rng, (0.0, 0.0, 0.0))
        surface = SurfaceKind.SEA if rng.random() < 0.85 else SurfaceKind.LAND
    else:
        model = random_turbine(rng)
        surface = None
    cam = sample_intrinsics(rng, width_px, height_px)
    if inspection_fraction > 0.0 and rng.random() < inspection_fraction:
        view = sample_inspection_view(rng, model)
    elif close_fraction > 0.0 and rng.random() < close_fraction:
        close: ViewSample | None = None
        if rng.random() < 0.15:  # a point of a plan flown close (its transit legs, farther out, are skipped)
            for _ in range(5):
                v = sample_inspection_view(rng, model, standoff_range_m=CLOSE_RANGE_M)
                if clearance_m(model, v.T_world_cam.t) <= CLOSE_RANGE_M[1] + 2.0:
                    close = replace(v, kind=ViewKind.CLOSE)
                    break
        if close is None:
            T, part, tgt, dist = sample_close_pose(rng, model, cam, clearance_m)
            close = ViewSample(T, ViewKind.CLOSE, part, tgt, dist)
        view = close
    else:
        view = sample_view(rng, model, cam)
    app = sample_appearance(rng, surface, detailed=detailed)
    turbines = [model]
    if rng.random() < 0.3:  # a wind farm: neighbours in a row, 4-8 rotor diameters apart
        row_dir = rng.uniform(0.0, 2.0 * np.pi)
        spacing = 2.0 * model.blade_length_m * float(rng.uniform(4.0, 8.0))
        yaw = model.nacelle_yaw_deg
        for k in (-2, -1, 1, 2):
            if rng.random() < 0.6:
                off = k * spacing * np.array([np.cos(row_dir), np.sin(row_dir)]) + rng.normal(0.0, 20.0, 2)
                nb = replace(
                    model,
                    base_ned_m=(float(off[0]), float(off[1]), 0.0),
                    nacelle_yaw_deg=float((yaw + rng.normal(0.0, 5.0)) % 360.0),
                    rotor_phase_deg=float(rng.uniform(0.0, 120.0)),
                    name=f"{model.name}-neighbour{k}",
                )
                if clearance_m(nb, view.T_world_cam.t) > MIN_CLEARANCE_M + 5.0:
                    turbines.append(nb)
    return SyntheticSample(tuple(turbines), cam, view, app)


def render_sample(sample: SyntheticSample, jpeg: bool = True) -> RenderResult:
    """Render a :class:`SyntheticSample` (``jpeg`` False: the caller encodes the JPEG itself)."""
    return render(list(sample.turbines), sample.cam, sample.view.T_world_cam, sample.appearance, jpeg=jpeg)


# ---- dataset writer --------------------------------------------------------------------------------------
def _image_seed(seed: int, index: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), int(index)])


def _make_one(
    task: tuple[Path, int, int, int, int, float, float, bool],
) -> tuple[dict[str, Any], dict[str, Any], float]:
    images_dir, seed, index, width, height, inspection_fraction, close_fraction, detailed = task
    t0 = time.perf_counter()
    rng = _image_seed(seed, index)
    sample = sample_scene(rng, width, height, inspection_fraction, close_fraction, detailed)
    res = render_sample(sample, jpeg=False)
    name = f"{index:06d}.jpg"
    quality = sample.appearance.jpeg_quality if sample.appearance.jpeg_quality is not None else 92
    bgr = cv2.cvtColor(res.image_rgb, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(images_dir / name), bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)]):
        raise DataError(f"{images_dir / name}: could not write the image")
    image = {"id": index + 1, "file_name": name, "width": width, "height": height}
    ann = coco_annotation(index + 1, sample.turbines[0], sample.cam, sample.view.T_world_cam, res)
    ann["turbine_loc"]["view"] = sample.view.kind.value
    bw = blade_width_px(sample.turbines[0], sample.cam, sample.view.T_world_cam, sample.appearance, res)
    ann["turbine_loc"]["blade_width_px"] = None if bw is None else round(bw, 2)
    return image, ann, time.perf_counter() - t0


def blade_width_px(
    model: TurbineModel, cam: CameraIntrinsics, T_world_cam: Pose, appearance: SceneAppearance, result: RenderResult
) -> float | None:
    """The widest blade's apparent width (px) in the image: the median over its visible span, None when none shows.

    The rendered section's silhouette width across the line of sight (:func:`sitl.render.blade_apparent_width_m`:
    the chord face-on, the thickness edge-on), times the focal length over the depth; a span point counts when it
    projects into the image onto a rendered blade pixel.
    """
    from sitl.render import blade_apparent_width_m

    sk = model.skeleton()
    hub = sk.points_ned_m[2]
    fr = np.linspace(0.05, 0.95, 19)
    f_px = 0.5 * (cam.fx_px + cam.fy_px)
    T_cw = T_world_cam.inverse()
    best: float | None = None
    for k, tip in enumerate(sk.points_ned_m[3:]):
        P = hub[None, :] + fr[:, None] * (tip - hub)[None, :]
        pr = project_points(cam, T_cw, P)
        z = T_cw.apply(P)[:, 2]
        ok = pr.in_image & (z > 0.1)
        if not ok.any():
            continue
        uv = np.rint(pr.uv_px[ok]).astype(int)
        on = result.part_mask[np.clip(uv[:, 1], 0, cam.height_px - 1), np.clip(uv[:, 0], 0, cam.width_px - 1)]
        sel = np.flatnonzero(ok)[on == int(Part.BLADE)]
        if len(sel) == 0:
            continue
        widths = []
        for j in sel:
            d = P[j] - T_world_cam.t
            wm = blade_apparent_width_m(model, k, float(fr[j]), d / np.linalg.norm(d), appearance.blade_pitch_deg,
                                        appearance.style)
            widths.append(wm * f_px / z[j])
        w = float(np.median(widths))
        best = w if best is None else max(best, w)
    return best


_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _worker_init() -> None:
    cv2.setNumThreads(1)


def write_synthetic_dataset(
    out_dir: Path | str,
    n: int,
    seed: int = 0,
    width: int = 320,
    height: int = 240,
    workers: int = 1,
    inspection_fraction: float = 0.0,
    show_progress: bool = False,
    close_fraction: float = 0.0,
    detailed: bool = False,
) -> Path:
    """Render ``n`` synthetic images into ``out_dir/images`` and write ``out_dir/annotations.json``.

    Returns the path of ``annotations.json``. ``workers`` > 1 renders in that many processes (the
    result does not depend on it). ``inspection_fraction``, ``close_fraction``, ``detailed``: see
    :func:`sample_scene`. ``show_progress``: a bar of the images rendered, on a terminal.
    """
    if n < 0:
        raise ValidationError(f"n must be >= 0, got {n}")
    if width < 16 or height < 16:
        raise ValidationError(f"image size must be at least 16x16, got {width}x{height}")
    if workers < 1:
        raise ValidationError(f"workers must be >= 1, got {workers}")
    if not 0.0 <= inspection_fraction <= 1.0:
        raise ValidationError(f"inspection_fraction must be within [0, 1], got {inspection_fraction}")
    if not 0.0 <= close_fraction <= 1.0:
        raise ValidationError(f"close_fraction must be within [0, 1], got {close_fraction}")
    out = Path(out_dir)
    images_dir = out / "images"
    try:
        images_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DataError(f"{images_dir}: cannot create the image folder ({exc.strerror})") from None
    tasks = [(images_dir, seed, i, width, height, inspection_fraction, close_fraction, detailed) for i in range(n)]
    t0 = time.perf_counter()
    if workers == 1 or n < 2:
        _worker_init()
        results = [_make_one(t) for t in progress(tasks, n, "synth-data", show_progress)]
    else:
        import multiprocessing as mp
        import os

        # One thread per worker process (numpy/OpenBLAS read these when the spawned child starts).
        saved = {k: os.environ.get(k) for k in _THREAD_VARS}
        os.environ.update({k: "1" for k in _THREAD_VARS})
        try:
            ctx = mp.get_context("spawn")
            with ctx.Pool(workers, initializer=_worker_init) as pool:
                it = pool.imap(_make_one, tasks, chunksize=max(1, min(16, n // (4 * workers))))
                results = list(progress(it, n, "synth-data", show_progress))
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
    elapsed = time.perf_counter() - t0
    coco = {
        "info": {
            "description": "turbine-loc synthetic turbine skeletons (sitl synth-data)",
            "seed": seed,
            "n_images": n,
            "width": width,
            "height": height,
            "inspection_fraction": inspection_fraction,
            "close_fraction": close_fraction,
            "detailed": detailed,
        },
        "categories": [COCO_CATEGORY],
        "images": [r[0] for r in results],
        "annotations": [r[1] for r in results],
    }
    path = out / "annotations.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(coco), encoding="utf-8")
    tmp.replace(path)
    if n:
        log.info("wrote %d images in %.1f s (%.1f images/s)", n, elapsed, n / max(elapsed, 1e-9))
    return path
