"""The detailed turbine style (nacelle shapes, spinners, cast shadows, wear), close-range views and their data set."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from companion.core.camera import CameraIntrinsics, project_points
from companion.core.frames import look_at
from companion.core.heatmaps import project_skeleton
from companion.core.skeleton import TurbineModel
from companion.perception.coco import load_coco
from sitl.appearance import NacelleShape, TurbineStyle, default_appearance, sample_appearance
from sitl.close_views import CLOSE_CLEARANCE_M
from sitl.render import Part, render
from sitl.synth_data import ViewKind, clearance_m, example_turbines, sample_scene, write_synthetic_dataset

CAM = CameraIntrinsics.from_fov(320, 240, 70.0)


@pytest.fixture(scope="module")
def onshore() -> TurbineModel:
    return replace(example_turbines()["onshore"], rotor_phase_deg=60.0, nacelle_yaw_deg=0.0)


def test_detailed_appearance_keeps_the_classic_draws() -> None:
    """The flights' camera draws the classic look; the detailed draw only adds to it (style, feathering, sun, hills)."""
    for seed in range(5):
        a = sample_appearance(np.random.default_rng(seed))
        b = sample_appearance(np.random.default_rng(seed), detailed=True)
        assert a.style is None and b.style is not None
        same = replace(b, style=None, blade_pitch_deg=a.blade_pitch_deg, sun_strength=a.sun_strength,
                       auto_exposure=False, horizon_relief_deg=0.0, horizon_haze=a.horizon_haze)
        assert same == a
        assert b.blade_pitch_deg == a.blade_pitch_deg or 80.0 <= b.blade_pitch_deg <= 90.0
        assert a.sun_strength <= b.sun_strength <= max(2.0 * a.sun_strength, a.sun_strength)
        assert b.auto_exposure and not a.auto_exposure and a.horizon_relief_deg == 0.0


@pytest.mark.parametrize("shape", list(NacelleShape))
def test_every_nacelle_shape_and_spinner_is_seen_at_the_tower_top(onshore: TurbineModel, shape: NacelleShape) -> None:
    pts = onshore.skeleton().points_ned_m
    T = look_at(pts[2] + np.array([12.0, 30.0, -4.0]), pts[1] + np.array([0.0, 0.0, -2.0]))
    counts = {}
    for cone in (False, True):
        app = replace(default_appearance(), style=TurbineStyle(nacelle=shape, cone_spinner=cone))
        res = render(onshore, CAM, T, app, camera_effects=False)
        counts[cone] = np.bincount(res.part_mask.ravel(), minlength=len(Part))
        top = project_points(CAM, T.inverse(), pts[1:2]).uv_px[0]
        u, v = int(round(top[0])), int(round(top[1]))
        win = res.part_mask[max(v - 25, 0) : v + 5, max(u - 25, 0) : u + 25]
        assert np.any(win == Part.NACELLE), f"{shape}: no nacelle above the tower top"
    assert counts[False][Part.HUB] > 20 and counts[True][Part.HUB] > 20
    assert counts[False][Part.NACELLE] > 200


def test_cast_shadows_darken_the_tower_under_the_nacelle_and_change_nothing_else(onshore: TurbineModel) -> None:
    pts = onshore.skeleton().points_ned_m
    T = look_at(pts[2] + np.array([-15.0, 12.0, 0.0]), pts[1])
    base = replace(default_appearance(), sun_azimuth_deg=200.0, sun_elevation_deg=35.0)
    lit = render(onshore, CAM, T, replace(base, style=TurbineStyle(shadows=False)), camera_effects=False)
    shaded = render(onshore, CAM, T, replace(base, style=TurbineStyle(shadows=True)), camera_effects=False)
    assert np.array_equal(lit.part_mask, shaded.part_mask)
    assert np.array_equal(lit.depth_m, shaded.depth_m)
    diff = lit.image_rgb.astype(int).sum(axis=2) - shaded.image_rgb.astype(int).sum(axis=2)
    assert diff.min() >= 0, "a shadow may only take light away"
    darker = diff > 30
    assert np.count_nonzero(darker & (lit.part_mask == Part.TOWER)) > 300  # the nacelle's shadow on the tower
    assert not np.any(darker & ~np.isfinite(lit.depth_m)), "the sky takes no shadow"


def test_the_tower_casts_its_shadow_on_the_ground(onshore: TurbineModel) -> None:
    base_pt = onshore.skeleton().points_ned_m[0]
    T = look_at(base_pt + np.array([20.0, 25.0, -15.0]), base_pt + np.array([-10.0, -30.0, 0.0]))
    app = replace(default_appearance(), sun_azimuth_deg=200.0, sun_elevation_deg=35.0)
    lit = render(onshore, CAM, T, replace(app, style=TurbineStyle(shadows=False)), camera_effects=False)
    shaded = render(onshore, CAM, T, replace(app, style=TurbineStyle(shadows=True)), camera_effects=False)
    diff = lit.image_rgb.astype(int).sum(axis=2) - shaded.image_rgb.astype(int).sum(axis=2)
    ground = (lit.part_mask == Part.BACKGROUND) & np.isfinite(lit.depth_m)
    assert np.count_nonzero((diff > 30) & ground) > 200


def test_leading_edge_erosion_and_soiling_darken_only_the_paint(onshore: TurbineModel) -> None:
    sk = onshore.skeleton().points_ned_m
    tip = sk[3]
    T = look_at(tip + onshore.rotor_axis_ned * 14.0 + np.array([0.0, 0.0, 2.0]), sk[2] + (tip - sk[2]) * 0.85)
    clean = render(onshore, CAM, T, replace(default_appearance(), style=TurbineStyle()), camera_effects=False)
    worn = render(onshore, CAM, T, replace(default_appearance(), style=TurbineStyle(erosion=1.0, soiling=0.8)),
                  camera_effects=False)
    blade = clean.part_mask == Part.BLADE
    assert np.count_nonzero(blade) > 2000
    d = clean.image_rgb.astype(int).sum(axis=2) - worn.image_rgb.astype(int).sum(axis=2)
    assert d.min() >= 0 and np.count_nonzero(d[blade] > 15) > 200
    assert np.all(d[~blade & (clean.part_mask == Part.BACKGROUND)] == 0)


def test_close_views_are_5_to_20_m_clear_of_the_structure_and_often_cut_by_the_border() -> None:
    cut = 0
    n = 40
    for i in range(n):
        s = sample_scene(np.random.default_rng([11, i]), 320, 240, close_fraction=1.0)
        assert s.view.kind is ViewKind.CLOSE
        model = s.turbines[0]
        gap = clearance_m(model, s.view.T_world_cam.t)
        assert CLOSE_CLEARANCE_M - 1e-6 <= gap <= 25.0, f"view {i}: {gap:.1f} m from the nearest surface"
        proj = project_skeleton(s.cam, s.view.T_world_cam, model.skeleton())
        # cut by the border: a line is seen and one of its ends is not in the image
        seen = [k for k, seg in enumerate(proj.lines_uv_px) if seg is not None]
        ends = ((0, 1), (1, 2), (2, 3), (2, 4), (2, 5))
        if any(not (proj.points_in_image[ends[k][0]] and proj.points_in_image[ends[k][1]]) for k in seen):
            cut += 1
    assert cut >= n // 2


def test_close_detailed_data_set_reads_back(tmp_path: Path) -> None:
    ann = write_synthetic_dataset(tmp_path, 4, seed=3, close_fraction=1.0, detailed=True)
    ds = load_coco(ann)
    assert len(ds) == 4
    assert all(it.has_turbine for it in ds.items)
    doc = ann.read_text(encoding="utf-8")
    assert '"view": "close"' in doc and '"detailed": true' in doc
    from sitl.eval_by_width import _bin, estimated_width, synthetic_widths

    widths = synthetic_widths(ann)
    assert set(widths) == {it.file_path.name for it in ds.items}
    seen = [w for w in widths.values() if w is not None]
    assert seen and max(seen) > 10.0  # close views: blades tens of pixels wide
    assert {_bin(3.0), _bin(10.0), _bin(45.0), _bin(None)} == {"<10px", "10-30px", ">30px", "no_blade"}
    it = ds.items[0]
    uv = np.full((6, 2), np.nan)
    uv[2], uv[3] = (100.0, 100.0), (100.0, 300.0)  # a 200 px blade in a 320x240 image
    est = estimated_width(replace(it, points_uv_px=uv, width_px=320, height_px=240), (320, 240))
    assert est is not None and abs(est - 200.0 * 0.045) < 1e-9


def test_real_photo_sheet_pairs_each_photo_with_a_synthetic_view(tmp_path: Path) -> None:
    import cv2

    from sitl.gallery_real import real_pairs, write_real_sheet

    photos = tmp_path / "photos"
    photos.mkdir()
    rows = ["saved_name\tview\tviewpoint\tbackground"]
    for k, (view, vp, bg) in enumerate([("whole, offshore farm", "sea level", "sea, clouds"),
                                        ("partial: hub+blades close", "drone close", "fields, low sun")]):
        cv2.imwrite(str(photos / f"p{k}.jpg"), np.full((300, 500, 3), 90 + 60 * k, np.uint8))
        rows.append(f"p{k}.jpg\t{view}\t{vp}\t{bg}")
    (photos / "VIEWS.tsv").write_text("\n".join(rows) + "\n", encoding="utf-8")
    pairs = real_pairs(photos, width=160, height=120)
    assert [p.name for p in pairs] == ["p0.jpg", "p1.jpg"]
    for p in pairs:
        assert p.photo_rgb.shape == p.synthetic_rgb.shape == (120, 160, 3)
        assert p.synthetic_rgb.std() > 5.0  # a rendered scene, not a blank
    sheet, syn = write_real_sheet(pairs, tmp_path / "out")
    img = cv2.imread(str(sheet))
    assert img is not None and img.shape == (120, 4 * 160, 3)
    assert cv2.imread(str(syn)).shape == (120, 4 * 160, 3)


def test_distant_hills_rise_over_the_horizon_in_the_sky_only(onshore: TurbineModel) -> None:
    base_pt = onshore.skeleton().points_ned_m[0]
    T = look_at(base_pt + np.array([300.0, 0.0, -20.0]), base_pt + np.array([0.0, 0.0, -20.0]))
    flat = render(onshore, CAM, T, replace(default_appearance(), style=TurbineStyle()), camera_effects=False)
    hills = render(onshore, CAM, T, replace(default_appearance(), style=TurbineStyle(), horizon_relief_deg=3.0),
                   camera_effects=False)
    assert np.array_equal(flat.depth_m, hills.depth_m) and np.array_equal(flat.part_mask, hills.part_mask)
    changed = np.any(flat.image_rgb != hills.image_rgb, axis=2)
    assert np.count_nonzero(changed) > 300
    ground = np.isfinite(flat.depth_m) & (flat.part_mask == Part.BACKGROUND)
    assert not np.any(changed & ground), "only sky pixels turn into hills (and turbine edges blended with them)"
    rows = np.nonzero(changed.any(axis=1))[0]
    assert rows.max() - rows.min() <= 3.0 * CAM.fy_px * np.radians(3.0) + 2  # within 3 deg over the horizon


def test_a_box_nacelle_carries_its_logo_panel(onshore: TurbineModel) -> None:
    sk = onshore.skeleton().points_ned_m
    T = look_at(sk[1] + np.array([-8.0, 25.0, -6.0]), sk[1] + np.array([-2.0, 0.0, -2.0]))
    res = {
        logo: render(onshore, CAM, T, replace(default_appearance(), style=TurbineStyle(logo=logo)),
                     camera_effects=False)
        for logo in (False, True)
    }
    img = res[True].image_rgb.astype(int)
    blue = (img[..., 2] - img[..., 0] > 40) & (res[True].part_mask == Part.NACELLE)
    assert np.count_nonzero(blue) > 30
    assert np.array_equal(res[False].part_mask, res[True].part_mask) or np.count_nonzero(
        res[False].part_mask != res[True].part_mask) < 10


@pytest.mark.parametrize("detailed", [False, True])
def test_blade_width_label_matches_the_rendered_silhouette_face_on_swung_and_feathered(detailed: bool) -> None:
    from sitl.closeup import axis_profiles, blade_closeup_pose
    from sitl.synth_data import blade_width_px

    model = replace(example_turbines()["onshore"], rotor_phase_deg=20.0)
    style = TurbineStyle() if detailed else None
    for pitch in (4.0, 85.0):
        for side in (0.0, 50.0):
            app = replace(default_appearance(), style=style, blade_pitch_deg=pitch)
            T = blade_closeup_pose(model, CAM, 40.0, detailed=style or False, side_deg=side)
            res = render(model, CAM, T, app, camera_effects=False)
            prof = axis_profiles(res.part_mask.astype(np.float32), res.part_mask, CAM, T, model,
                                 span_fracs=np.linspace(0.45, 0.55, 5), half_length_px=60.0)
            seen = float(np.nanmedian(prof.silhouette()[0]))
            w = blade_width_px(model, CAM, T, app, res)
            assert w is not None and abs(w - seen) <= 0.15 * seen + 1.5, f"pitch {pitch}, side {side}: {w} vs {seen}"
