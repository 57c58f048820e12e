"""The synthetic camera: labels lie on the rendered structure, close/partial views, occlusion, determinism."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from companion.core.camera import CameraIntrinsics, project_points
from companion.core.frames import Pose, look_at
from companion.core.heatmaps import project_skeleton
from companion.core.skeleton import LINE_CLASSES, LineClass, TurbineModel
from sitl.appearance import SurfaceKind, default_appearance, sample_appearance
from sitl.render import Part, render
from sitl.synth_data import example_turbines

CAM = CameraIntrinsics.from_fov(320, 240, 70.0)
UP = np.array([0.0, 0.0, -1.0])


@pytest.fixture(scope="module")
def onshore() -> TurbineModel:
    return replace(example_turbines()["onshore"], rotor_phase_deg=25.0)


def _frame(model: TurbineModel) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    p = model.skeleton().points_ned_m
    yaw = np.radians(model.nacelle_yaw_deg)
    a = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    s = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    return p, a, s, p[2]


def _views(model: TurbineModel) -> dict[str, Pose]:
    p, a, s, hub = _frame(model)
    base, tip = p[0], p[3]
    mid = base + UP * 50.0
    return {
        "whole front": look_at(mid + a * 150.0 + s * 20.0 + UP * 10.0, mid),
        "whole rear quarter": look_at(mid - a * 100.0 + s * 90.0 + UP * 40.0, mid),
        "whole side": look_at(mid + s * 140.0, mid),
        "close tower": look_at(base + a * 9.0 + s * 3.0 + UP * 30.0, base + UP * 33.0),
        "close blade": look_at(hub + (tip - hub) * 0.5 + a * 12.0, hub + (tip - hub) * 0.5),
        "close hub": look_at(hub + a * 14.0 + s * 4.0 + UP * 2.0, hub),
        "along the blade": look_at(hub + (tip - hub) * 0.3 + a * 5.0, tip),
    }


def _label_agreement(model: TurbineModel, cam: CameraIntrinsics, T: Pose) -> dict[LineClass, tuple[float, float, int]]:
    """Per line class: (fraction of unoccluded in-image label samples on turbine pixels, on their own part, count)."""
    res = render(model, cam, T, default_appearance(), camera_effects=False)
    sk = model.skeleton(s_tower=60, s_hub=8, s_blade=60)
    pts, line_idx, _ = sk.line_samples()
    proj = project_points(cam, T.inverse(), pts)
    ap = model.appearance
    margin = {
        LineClass.TOWER: ap.tower_base_diameter_m,
        LineClass.TOWER_HUB: ap.nacelle_length_m,
        LineClass.BLADE: ap.blade_root_chord_m,
    }
    # The tower-hub line runs through the nacelle, hub and blade roots: any turbine part is its own.
    own = {LineClass.TOWER: {Part.TOWER}, LineClass.TOWER_HUB: set(Part) - {Part.BACKGROUND},
           LineClass.BLADE: {Part.BLADE, Part.HUB}}
    out = {}
    for cls in LineClass:
        sel = proj.in_image & np.array([LINE_CLASSES[i] is cls for i in line_idx])
        if not sel.any():
            continue
        uv = np.rint(proj.uv_px[sel]).astype(int)
        uv[:, 0] = np.clip(uv[:, 0], 0, cam.width_px - 1)
        uv[:, 1] = np.clip(uv[:, 1], 0, cam.height_px - 1)
        depth = res.depth_m[uv[:, 1], uv[:, 0]]
        unoccluded = depth >= proj.depth_m[sel] - margin[cls]
        if unoccluded.sum() < 5:
            continue
        part = res.part_mask[uv[:, 1], uv[:, 0]][unoccluded]
        on = float(np.mean(part > 0))
        on_own = float(np.mean(np.isin(part, [int(x) for x in own[cls]])))
        out[cls] = (on, on_own, int(unoccluded.sum()))
    return out


@pytest.mark.parametrize("view", ["whole front", "whole rear quarter", "whole side", "close tower", "close blade",
                                  "close hub", "along the blade"])
def test_label_lines_lie_on_rendered_turbine(onshore: TurbineModel, view: str) -> None:
    T = _views(onshore)[view]
    agreement = _label_agreement(onshore, CAM, T)
    assert agreement, f"{view}: no label samples in view"
    for cls, (on, on_own, n) in agreement.items():
        assert on > 0.9, f"{view}: only {on:.0%} of {n} unoccluded {cls.name} label samples fall on turbine pixels"
        assert on_own > 0.9, f"{view}: only {on_own:.0%} of {n} {cls.name} label samples fall on their own part"


def test_label_lines_lie_on_rendered_turbine_with_lens_distortion(onshore: TurbineModel) -> None:
    cam = CameraIntrinsics(320, 240, CAM.fx_px, CAM.fy_px, 161.0, 118.0, (-0.12, 0.02, 0.0, 0.0, 0.0))
    for view in ("whole front", "close blade"):
        for cls, (on, _, n) in _label_agreement(onshore, cam, _views(onshore)[view]).items():
            assert on > 0.9, f"{view}, distorted: {on:.0%} of {n} {cls.name} samples on turbine pixels"


def test_large_offshore_turbine_labels_agree() -> None:
    model = example_turbines()["offshore"]
    p, a, s, hub = _frame(model)
    mid = p[0] + UP * 70.0
    for T in (look_at(mid + a * 220.0 + s * 60.0, mid), look_at(hub + a * 20.0 + s * 5.0, hub)):
        for cls, (on, _, n) in _label_agreement(model, CAM, T).items():
            assert on > 0.9, f"offshore: {on:.0%} of {n} {cls.name} samples on turbine pixels"


def test_close_partial_views_fill_the_frame(onshore: TurbineModel) -> None:
    p, a, s, hub = _frame(onshore)
    base, tip = p[0], p[3]
    # 8 m from the middle of a blade, looking at it.
    blade_mid = hub + 0.5 * (tip - hub)
    res = render(onshore, CAM, look_at(blade_mid + a * 8.0, blade_mid), camera_effects=False)
    assert np.mean(res.part_mask == Part.BLADE) > 0.15
    # 3 m from the tower wall.
    res = render(onshore, CAM, look_at(base + a * 4.7 + UP * 40.0, base + UP * 40.0), camera_effects=False)
    assert np.mean(res.part_mask == Part.TOWER) > 0.5
    assert res.image_rgb.shape == (240, 320, 3) and res.image_rgb.dtype == np.uint8


def test_structure_behind_the_camera_is_clipped_not_mirrored(onshore: TurbineModel) -> None:
    p, a, s, hub = _frame(onshore)
    tip = p[3]
    # Standing 5 m in front of mid-span, looking out along the blade: the hub is behind the camera.
    eye = hub + 0.5 * (tip - hub) + a * 5.0
    T = look_at(eye, tip + a * 5.0)
    res = render(onshore, CAM, T, camera_effects=False)
    proj = project_skeleton(CAM, T, onshore.skeleton())
    assert not np.isfinite(proj.points_uv_px[2]).all(), "the hub should be behind the camera"
    assert proj.lines_uv_px[2] is not None, "the visible half of blade 1 should still be labelled"
    assert np.mean(res.part_mask == Part.BLADE) > 0.02
    # Looking the other way (at the hub), the same blade fills much of the view.
    res_back = render(onshore, CAM, look_at(eye, hub), camera_effects=False)
    assert np.mean(res_back.part_mask > 0) > np.mean(res.part_mask > 0)
    # Nothing of the turbine appears when it is entirely behind the camera.
    res_away = render(onshore, CAM, look_at(eye, eye + (eye - hub) + a * 30.0), camera_effects=False)
    assert np.count_nonzero(res_away.part_mask) == 0


def test_nearer_part_wins(onshore: TurbineModel) -> None:
    model = replace(onshore, rotor_phase_deg=180.0, nacelle_yaw_deg=0.0)  # blade 1 straight down, rotor faces north
    p, a, s, hub = _frame(model)
    target = hub + 0.6 * (p[3] - hub)  # on blade 1, in front of the tower
    tower_pt = np.array([p[0][0], p[0][1], target[2]])
    for eye, nearer in ((target + a * 60.0, Part.BLADE), (tower_pt - a * 60.0, Part.TOWER)):
        T = look_at(eye, target)
        res = render(model, CAM, T, camera_effects=False)
        uv = project_points(CAM, T.inverse(), target[None]).uv_px[0]
        u, v = int(round(uv[0])), int(round(uv[1]))
        assert res.part_mask[v, u] == nearer
        d_blade = float(np.linalg.norm(target - eye))
        d_tower = float(np.linalg.norm(tower_pt - eye))
        assert res.depth_m[v, u] < min(d_blade, d_tower) + 0.5


def test_render_is_deterministic_for_a_seed(onshore: TurbineModel) -> None:
    T = _views(onshore)["whole rear quarter"]
    app = sample_appearance(np.random.default_rng(5), SurfaceKind.SEA)
    a = render(onshore, CAM, T, app)
    b = render(onshore, CAM, T, sample_appearance(np.random.default_rng(5), SurfaceKind.SEA))
    assert np.array_equal(a.image_rgb, b.image_rgb)
    assert np.array_equal(a.part_mask, b.part_mask)
    other = replace(sample_appearance(np.random.default_rng(6), SurfaceKind.SEA), blade_pitch_deg=app.blade_pitch_deg)
    c = render(onshore, CAM, T, other)
    assert not np.array_equal(a.image_rgb, c.image_rgb)
    assert np.array_equal(a.part_mask, c.part_mask)  # the geometry does not depend on the look


def test_sky_above_and_ground_below_the_horizon(onshore: TurbineModel) -> None:
    p, a, s, _ = _frame(onshore)
    eye = p[0] - a * 300.0 + UP * 2.0  # 2 m up, looking level, away from the turbine
    res = render(onshore, CAM, look_at(eye, eye - a * 100.0), camera_effects=False)
    assert np.isinf(res.depth_m[:100]).all()  # sky
    assert np.isfinite(res.depth_m[140:]).all()  # ground
    assert np.count_nonzero(res.part_mask) == 0


def test_wind_farm_instance_mask(onshore: TurbineModel) -> None:
    other = replace(onshore, base_ned_m=(0.0, 300.0, 0.0))
    p, a, s, _ = _frame(onshore)
    mid = np.array([0.0, 150.0, -50.0])
    T = look_at(mid + np.array([-400.0, 0.0, 0.0]), mid)
    res = render([onshore, other], CAM, T, camera_effects=False)
    assert {1, 2} <= set(np.unique(res.instance_mask).tolist())
    assert np.all((res.instance_mask > 0) == (res.part_mask > 0))
