"""Close-range inspection views (5-20 m) for synthetic training data: blade passes, hub surveys, tower climbs.

An inspection flight spends most of its time a few metres to twenty from the structure, where a blade is tens of
pixels wide and the turbine is cut by the image border. ``sitl synth-data --close-fraction`` takes 15 % of its
close views from a random inspection plan flown at a 5-20 m standoff
(:func:`sitl.synth_data.sample_inspection_view`) and the rest from :func:`sample_close_pose`:

- **blade pass** (47 % of these): facing a point of a random blade (10-95 % of its span) from 5-20 m, from in
  front of or behind the rotor, swung up to 60 deg round the blade's axis;
- **hub survey** (24 %): the hub from 5-20 m (beyond the spinner), up to 80 deg round the rotor axis from the
  front, 15 % from behind, up to 30 deg above or below;
- **tower climb** (29 %): a point of the tower at a random height from 5-20 m of its surface, looking level
  within +-20 deg.

In 40 % of the views the camera is aimed off its target by 50-95 % of the half field of view in a random
direction: the structure is cut by the image border (the case the shipped network misses); otherwise by up to
10 %. A degree-scale roll is added. Distances are log-uniform (as many views at 5-10 m as at 10-20 m).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from companion.core.camera import CameraIntrinsics
from companion.core.frames import FloatArray, Pose, look_at, so3_exp
from companion.core.skeleton import TurbineModel
from companion.errors import ValidationError
from sitl.render import Part

#: Range of the camera's distance from its target surface (m).
CLOSE_RANGE_M = (5.0, 20.0)
#: Closest the camera may come to any surface (m).
CLOSE_CLEARANCE_M = 2.5


def _distance(rng: np.random.Generator) -> float:
    lo, hi = CLOSE_RANGE_M
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


def sample_close_pose(
    rng: np.random.Generator,
    model: TurbineModel,
    cam: CameraIntrinsics,
    clearance_m: Callable[[TurbineModel, FloatArray], float],
) -> tuple[Pose, Part, tuple[float, float, float], float]:
    """A close blade pass, hub survey or tower climb view (module docstring).

    ``clearance_m(model, point)``: distance from a point to the turbine's surfaces. Returns ``(T_world_cam, the
    part aimed at, the target point (world NED), the distance to it)``.
    """
    kind = str(rng.choice(["blade", "hub", "tower"], p=[0.47, 0.24, 0.29]))
    pts = model.skeleton().points_ned_m
    base, hub = pts[0], pts[2]
    ap = model.appearance
    a = model.rotor_axis_ned
    up = np.array([0.0, 0.0, -1.0])
    hfov = 2.0 * np.arctan(cam.width_px / (2.0 * cam.fx_px))
    vfov = 2.0 * np.arctan(cam.height_px / (2.0 * cam.fy_px))
    for _ in range(100):
        if kind == "blade":
            part = Part.BLADE
            tip = pts[3 + int(rng.integers(3))]
            b = (tip - hub) / np.linalg.norm(tip - hub)
            target = hub + (tip - hub) * float(rng.uniform(0.1, 0.95))
            c = np.cross(a, b)
            front = 1.0 if rng.random() < 0.65 else -1.0
            sw = np.radians(rng.uniform(-60.0, 60.0))
            d = _distance(rng) + 0.5 * ap.blade_root_chord_m
            eye = target + d * (front * np.cos(sw) * a + np.sin(sw) * c)
        elif kind == "hub":
            part = Part.HUB
            target = hub.copy()
            up_n = up - np.dot(up, a) * a
            up_n /= np.linalg.norm(up_n)
            side = np.cross(up_n, a)
            az = np.radians(rng.uniform(-80.0, 80.0)) + (np.pi if rng.random() < 0.15 else 0.0)
            el = np.radians(rng.uniform(-30.0, 30.0))
            d = _distance(rng) + ap.hub_diameter_m
            eye = target + d * (np.cos(el) * (np.cos(az) * a + np.sin(az) * side) + np.sin(el) * up_n)
        else:
            part = Part.TOWER
            z = float(rng.uniform(2.0, model.tower_height_m))
            target = base + up * z
            az = rng.uniform(0.0, 2.0 * np.pi)
            r = ap.tower_base_diameter_m / 2.0
            d = _distance(rng) + r
            el = np.radians(rng.uniform(-20.0, 20.0))
            eye = target + d * np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), -np.sin(el)])
        if float(base[2] - eye[2]) < 2.0 or clearance_m(model, eye) < CLOSE_CLEARANCE_M:
            continue
        T = look_at(eye, target)
        if rng.random() < 0.4:  # the structure cut by the image border
            f, psi = rng.uniform(0.5, 0.95), rng.uniform(0.0, 2.0 * np.pi)
        else:
            f, psi = rng.uniform(0.0, 0.1), rng.uniform(0.0, 2.0 * np.pi)
        yaw_off, pitch_off = f * 0.5 * hfov * np.cos(psi), f * 0.5 * vfov * np.sin(psi)
        roll = np.radians(rng.normal(0.0, 8.0))
        R_off = so3_exp([0.0, yaw_off, 0.0]) @ so3_exp([pitch_off, 0.0, 0.0]) @ so3_exp([0.0, 0.0, roll])
        T = Pose(T.R @ R_off, T.t)
        tgt = (float(target[0]), float(target[1]), float(target[2]))
        return T, part, tgt, float(np.linalg.norm(eye - target))
    raise ValidationError(f"could not sample a clear close {kind} view of turbine {model.name!r}")
