"""Active search on rendered heatmaps: accuracy from a perturbed pose, thresholds, visibility, guards."""

from __future__ import annotations

import numpy as np
import pytest

from companion.core.camera import CameraIntrinsics, project_points
from companion.core.frames import Pose, look_at, so3_exp
from companion.core.heatmaps import N_CHANNELS, project_skeleton, projected_from_landmarks, render_heatmaps
from companion.core.search import Correspondences, SearchConfig, find_correspondences
from companion.core.skeleton import LINES, Skeleton, TurbineModel
from companion.errors import ValidationError

CAM = CameraIntrinsics.from_fov(320, 240, 70.0)
_CFG = SearchConfig()
ALL_POINTS = SearchConfig(point_classes=("base", "top", "hub", "tip"))
SKELETON = TurbineModel(nacelle_yaw_deg=180.0, rotor_phase_deg=20.0).skeleton(_CFG.s_tower, _CFG.s_hub, _CFG.s_blade)
_T0 = look_at([-170.0, 20.0, -60.0], [0.0, 0.0, -55.0])
T_TRUE = Pose(_T0.R @ so3_exp([0.0, 0.0, np.radians(8.0)]), _T0.t)  # rolled: no axis-aligned lines
# A GPS/IMU-like error: about 1 m and 1 deg, moving the projections by several pixels.
T_SEARCH = Pose(T_TRUE.R @ so3_exp([0.008, -0.012, 0.006]), T_TRUE.t + np.array([0.8, -0.6, 0.5]))


@pytest.fixture(scope="module")
def truth():
    proj = project_skeleton(CAM, T_TRUE, SKELETON)
    assert proj.points_in_image.all()
    return proj, render_heatmaps(proj)


def _dist_to_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    d = b - a
    t = np.clip(float((p - a) @ d) / float(d @ d), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + t * d)))


def _skeleton_at_pixels(uv: list[tuple[float, float] | None], depth_m: float = 50.0) -> Skeleton:
    """A skeleton whose points project (identity camera pose) at ``uv``; None puts a point behind the camera."""
    pts = []
    for p in uv:
        if p is None:
            pts.append([0.0, 0.0, -10.0])
        else:
            x = (p[0] - CAM.cx_px) / CAM.fx_px
            y = (p[1] - CAM.cy_px) / CAM.fy_px
            pts.append([x * depth_m, y * depth_m, depth_m])
    return Skeleton(np.array(pts))


def _heat_from_landmarks(uv: list[tuple[float, float] | None], visible: list[bool]) -> np.ndarray:
    arr = np.array([[np.nan, np.nan] if p is None else p for p in uv], dtype=float)
    return render_heatmaps(projected_from_landmarks(arr, np.array(visible), CAM.width_px, CAM.height_px))


def test_default_searches_hub_and_tips_only(truth):
    _, heat = truth
    c = find_correspondences(heat, CAM, T_SEARCH, SKELETON, SearchConfig())
    assert c.point_index.tolist() == [2, 3, 4, 5]  # the tower base and top are left out
    assert c.n_lines == find_correspondences(heat, CAM, T_SEARCH, SKELETON, ALL_POINTS).n_lines
    c = find_correspondences(heat, CAM, T_SEARCH, SKELETON, SearchConfig(point_classes=("base",)))
    assert c.point_index.tolist() == [0]


@pytest.mark.parametrize("classes", [("hub", "hubs"), ("tip", "tip")])
def test_point_classes_must_be_known_and_distinct(classes: tuple[str, ...]):
    with pytest.raises(ValidationError, match="search point_classes must be distinct names"):
        SearchConfig(point_classes=classes)


def test_points_found_from_perturbed_pose(truth):
    proj, heat = truth
    c = find_correspondences(heat, CAM, T_SEARCH, SKELETON, ALL_POINTS)
    assert c.point_index.tolist() == [0, 1, 2, 3, 4, 5]
    pred = project_points(CAM, T_SEARCH.inverse(), SKELETON.points_ned_m).uv_px
    assert np.allclose(c.point_pred_uv_px, pred)
    assert np.max(np.linalg.norm(pred - proj.points_uv_px, axis=1)) > 3.0  # the search had work to do
    err = np.linalg.norm(c.point_uv_px - proj.points_uv_px[c.point_index], axis=1)
    assert err.max() < 0.5
    assert np.allclose(c.point_world_ned_m, SKELETON.points_ned_m)
    assert np.all(c.point_score > 0.9)


def test_subpixel_refinement_matters(truth):
    proj, heat = truth
    fine = find_correspondences(heat, CAM, T_SEARCH, SKELETON, SearchConfig(subpixel=True))
    coarse = find_correspondences(heat, CAM, T_SEARCH, SKELETON, SearchConfig(subpixel=False))
    assert np.allclose(coarse.point_uv_px, np.round(coarse.point_uv_px))
    e_fine = np.linalg.norm(fine.point_uv_px - proj.points_uv_px[fine.point_index], axis=1)
    e_coarse = np.linalg.norm(coarse.point_uv_px - proj.points_uv_px[coarse.point_index], axis=1)
    assert e_fine.max() < 0.05 < e_coarse.max()


def test_line_matches_lie_on_true_lines(truth):
    proj, heat = truth
    cfg = SearchConfig()
    c = find_correspondences(heat, CAM, T_SEARCH, SKELETON, cfg)
    n_samples = cfg.s_tower + cfg.s_hub + 3 * cfg.s_blade
    assert c.n_lines >= 0.9 * n_samples
    # From this side the tower-to-hub line is seen nearly end-on (a few pixels long): not searched.
    assert set(c.line_index.tolist()) >= {0, 2, 3, 4}
    ends = proj.points_uv_px
    dist = [
        _dist_to_segment(p, ends[LINES[i][0]], ends[LINES[i][1]])
        for p, i in zip(c.line_uv_px, c.line_index, strict=True)
    ]
    assert max(dist) < 0.5
    # Search directions: unit, perpendicular to the predicted projected line; measured - predicted along it.
    pred_ends = project_points(CAM, T_SEARCH.inverse(), SKELETON.points_ned_m).uv_px
    assert np.allclose(np.linalg.norm(c.line_normal_px, axis=1), 1.0)
    for n, i, q, m in zip(c.line_normal_px, c.line_index, c.line_pred_uv_px, c.line_uv_px, strict=True):
        d = pred_ends[LINES[i][1]] - pred_ends[LINES[i][0]]
        assert abs(n @ d) / np.linalg.norm(d) < 1e-6
        off = m - q
        assert abs(off[0] * n[1] - off[1] * n[0]) < 1e-6
        assert np.linalg.norm(off) <= cfg.line_search_length_px / 2 + 0.5
    # The model points are the line samples.
    world, idx, _ = SKELETON.line_samples()
    for w, i in zip(c.line_world_ned_m, c.line_index, strict=True):
        k = np.argmin(np.linalg.norm(world - w, axis=1))
        assert np.allclose(world[k], w) and idx[k] == i


def test_sample_counts_come_from_config(truth):
    _, heat = truth
    c = find_correspondences(heat, CAM, T_SEARCH, SKELETON, SearchConfig(s_tower=3, s_hub=0, s_blade=2))
    assert np.bincount(c.line_index, minlength=5).tolist() <= [3, 0, 2, 2, 2]
    assert 1 not in c.line_index.tolist()


def test_thresholds_drop_weak_responses(truth):
    _, heat = truth
    # A left-to-right brightness ramp gives responses of every strength.
    heat = (heat * np.linspace(0.35, 1.0, heat.shape[2], dtype=np.float32)[None, None, :]).astype(np.float32)
    cfg = SearchConfig()
    full = find_correspondences(heat, CAM, T_SEARCH, SKELETON, cfg)
    # Scaling the heatmaps by 0.5 keeps exactly the matches whose score was above 2 x threshold.
    half = find_correspondences(heat * 0.5, CAM, T_SEARCH, SKELETON, cfg)
    assert half.point_index.tolist() == full.point_index[full.point_score > 0.6].tolist()
    assert np.allclose(half.line_world_ned_m, full.line_world_ned_m[full.line_score > 0.6])
    assert 0 < half.n_lines < full.n_lines
    weak = find_correspondences(heat * 0.25, CAM, T_SEARCH, SKELETON, cfg)
    assert (weak.n_points, weak.n_lines) == (0, 0)
    # Each threshold acts on its own kind: weak point channels, strict point threshold -> lines only.
    weak_points = heat.copy()
    weak_points[3:] *= 0.5
    strict = find_correspondences(weak_points, CAM, T_SEARCH, SKELETON, SearchConfig(point_threshold=0.55))
    assert strict.n_points == 0 and strict.n_lines == full.n_lines


def test_off_image_or_behind_yields_none(truth):
    _, heat = truth
    eye = T_TRUE.t
    away = look_at(eye, eye + np.array([-100.0, 0.0, 0.0]))  # turbine behind the camera
    side = look_at(eye, eye + np.array([0.0, 100.0, 0.0]))  # turbine 90 deg to the left
    for T in (away, side):
        c = find_correspondences(heat, CAM, T, SKELETON, SearchConfig())
        assert (c.n_points, c.n_lines) == (0, 0)


def test_empty_heatmaps_yield_none():
    heat = np.zeros((N_CHANNELS, CAM.height_px, CAM.width_px), np.float32)
    c = find_correspondences(heat, CAM, T_SEARCH, SKELETON, SearchConfig())
    assert (c.n_points, c.n_lines) == (0, 0)
    assert c.point_uv_px.shape == (0, 2) and c.line_world_ned_m.shape == (0, 3)


def test_bad_heatmaps_rejected(truth):
    _, heat = truth
    cfg = SearchConfig()
    for bad_value in (np.nan, np.inf):
        bad = heat.copy()
        bad[4, 10, 10] = bad_value
        with pytest.raises(ValidationError, match="NaN/inf"):
            find_correspondences(bad, CAM, T_SEARCH, SKELETON, cfg)
    with pytest.raises(ValidationError, match=r"\(6, 240, 320\)"):
        find_correspondences(heat[:6], CAM, T_SEARCH, SKELETON, cfg)
    with pytest.raises(ValidationError, match=r"\(7, 120, 160\)"):
        find_correspondences(heat[:, ::2, ::2], CAM, T_SEARCH, SKELETON, cfg)
    with pytest.raises(ValidationError, match="floating"):
        find_correspondences((heat * 255).astype(np.uint8), CAM, T_SEARCH, SKELETON, cfg)


def test_line_nearly_parallel_to_search_direction():
    # Heatmap: one horizontal tower ridge at v = 120.
    heat = _heat_from_landmarks([(20.0, 120.0), (300.0, 120.0), None, None, None, None], [False] * 6)

    def tower_at(angle_from_vertical_deg: float) -> Skeleton:
        a = np.radians(angle_from_vertical_deg)
        d = 100.0 * np.array([np.sin(a), np.cos(a)])
        c = np.array([160.3, 129.5])  # one sample's search line crosses the ridge
        return _skeleton_at_pixels([tuple(c + d), tuple(c - d), None, None, None, None])

    T = Pose.identity()
    # Model tower 45 deg from the ridge normal: the search crosses the ridge obliquely; matches lie on it.
    c45 = find_correspondences(heat, CAM, T, tower_at(45.0), SearchConfig())
    assert c45.n_lines >= 2 and set(c45.line_index.tolist()) == {0}
    assert np.all(np.abs(c45.line_uv_px[:, 1] - 120.0) < 0.5)
    # Model tower nearly vertical: the search runs almost along the ridge; where the maximum falls along
    # it is arbitrary, so no correspondence (unless the guard is switched off).
    c5 = find_correspondences(heat, CAM, T, tower_at(5.0), SearchConfig())
    assert c5.n_lines == 0
    unguarded = find_correspondences(heat, CAM, T, tower_at(5.0), SearchConfig(line_max_angle_deg=90.0))
    assert unguarded.n_lines >= 1


def test_line_seen_end_on_is_not_searched():
    # Tower pointing straight at the camera: its projection is a point, the search direction is undefined.
    heat = _heat_from_landmarks([(150.0, 120.0), (170.0, 120.0), None, None, None, None], [False] * 6)
    sk = Skeleton(
        np.array([[0.0, 0.0, 20.0], [0.0, 0.0, 60.0], [0, 0, -10], [0, 0, -10], [0, 0, -10], [0, 0, -10]])
    )
    c = find_correspondences(heat, CAM, Pose.identity(), sk, SearchConfig())
    assert c.n_lines == 0


def test_blade_tips_sharing_a_peak_go_to_the_nearer():
    tip_visible = [False, False, False, True, False, False]
    heat = _heat_from_landmarks([None, None, None, (100.3, 100.0), None, None], tip_visible)
    T = Pose.identity()
    for near, far in ((3, 4), (4, 3)):
        uv: list[tuple[float, float] | None] = [None, None, None, None, None, (250.0, 60.0)]
        uv[near] = (95.0, 101.0)
        uv[far] = (108.0, 99.0)
        c = find_correspondences(heat, CAM, T, _skeleton_at_pixels(uv), SearchConfig())
        assert c.point_index.tolist() == [near]
        assert np.allclose(c.point_uv_px[0], [100.3, 100.0], atol=0.1)


def test_window_rim_slope_is_not_a_peak():
    hub_visible = [False, False, True, False, False, False]
    heat = _heat_from_landmarks([None, None, (160.0, 120.0), None, None, None], hub_visible)
    sk = _skeleton_at_pixels([None, None, (175.0, 120.0), None, None, None])  # 15 px away, window radius 12
    assert find_correspondences(heat, CAM, Pose.identity(), sk, SearchConfig()).n_points == 0
    c = find_correspondences(heat, CAM, Pose.identity(), sk, SearchConfig(require_local_max=False))
    assert c.n_points == 1 and abs(np.linalg.norm(c.point_uv_px[0] - [175.0, 120.0]) - 12.0) < 1.0


def test_distorted_camera_lines():
    cam = CameraIntrinsics(320, 240, 230.0, 232.0, 161.0, 118.5, (-0.15, 0.04, 0.0005, -0.0003, 0.0))
    proj = project_skeleton(cam, T_TRUE, SKELETON)
    heat = render_heatmaps(proj)
    c = find_correspondences(heat, cam, T_SEARCH, SKELETON, ALL_POINTS)
    assert c.n_points >= 5 and c.n_lines >= 30
    for p, i in zip(c.line_uv_px, c.line_index, strict=True):
        poly = proj.lines_uv_px[i]
        assert poly is not None
        d = min(_dist_to_segment(p, poly[k], poly[k + 1]) for k in range(len(poly) - 1))
        assert d < 0.6


def test_empty_and_config_validation():
    e = Correspondences.empty()
    assert (e.n_points, e.n_lines) == (0, 0) and e.line_normal_px.shape == (0, 2)
    for bad in (
        dict(line_samples=2),
        dict(point_radius_px=0.0),
        dict(point_threshold=1.0),
        dict(min_depth_m=0.0),
    ):
        with pytest.raises(ValidationError):
            SearchConfig(**bad)


def test_line_with_one_end_behind_the_camera():
    # Close view: the tower starts behind the camera; only its near-plane-clipped part is visible.
    pts = np.array([[-3.0, 4.0, -6.0], [2.0, -1.0, 30.0], [0, 0, -10], [0, 0, -10], [0, 0, -10], [0, 0, -10]])
    sk = Skeleton(pts, _CFG.s_tower, _CFG.s_hub, _CFG.s_blade)
    proj = project_skeleton(CAM, Pose.identity(), sk)
    poly = proj.lines_uv_px[0]
    assert poly is not None and not proj.points_in_image[0]
    heat = render_heatmaps(proj)
    T = Pose(so3_exp([0.004, -0.006, 0.01]), [0.05, -0.05, 0.0])
    c = find_correspondences(heat, CAM, T, sk, SearchConfig())
    tower = c.line_index == 0
    assert np.count_nonzero(tower) >= 3
    depth = T.inverse().apply(c.line_world_ned_m)[:, 2]
    assert np.all(depth >= SearchConfig().min_depth_m)
    _, idx, _ = sk.line_samples()
    assert np.count_nonzero(tower) < np.count_nonzero(idx == 0)  # samples behind the camera were skipped
    for p, i in zip(c.line_uv_px, c.line_index, strict=True):  # the top-hub line is partly visible too
        seg = proj.lines_uv_px[i]
        assert seg is not None and _dist_to_segment(p, seg[0], seg[-1]) < 0.5


def test_windows_sized_from_the_pose_uncertainty_find_a_far_off_turbine(truth):
    """From 4 m and 6 deg off (a first lock on a standard GNSS and compass near the tower; here 170 m away, where
    the heading dominates: ~24 px), the fixed windows miss most lines; windows sized from that pose's
    covariance (3 sigma, projected at the skeleton's depth) find them, on the true lines."""
    from companion.core.search import window_for_uncertainty

    proj, heat = truth
    T_far = Pose(T_TRUE.R @ so3_exp([0.0, np.radians(6.0), 0.0]), T_TRUE.t + np.array([0.0, 3.0, 2.5]))
    cfg = SearchConfig()
    P = np.diag([np.radians(4.0) ** 2] * 3 + [4.0**2] * 3)
    wide = window_for_uncertainty(cfg, CAM, T_far, SKELETON.points_ned_m, P)
    assert wide.line_search_length_px > cfg.line_search_length_px and wide.point_radius_px > cfg.point_radius_px
    assert wide.line_search_length_px <= 2 * cfg.max_window_half_px + 1e-9
    spacing = cfg.line_search_length_px / (cfg.line_samples - 1)
    assert wide.line_search_length_px / (wide.line_samples - 1) <= spacing + 1e-9
    fixed = find_correspondences(heat, CAM, T_far, SKELETON, cfg)
    found = find_correspondences(heat, CAM, T_far, SKELETON, wide)
    assert found.n_lines > 2 * fixed.n_lines
    ends = proj.points_uv_px
    dist = [
        _dist_to_segment(p, ends[LINES[i][0]], ends[LINES[i][1]])
        for p, i in zip(found.line_uv_px, found.line_index, strict=True)
    ]
    assert np.median(dist) < 1.0
    # A tight covariance (tracking) leaves the configured windows; none or no sigmas: unchanged.
    tight = np.diag([np.radians(0.05) ** 2] * 3 + [0.05**2] * 3)
    assert window_for_uncertainty(cfg, CAM, T_far, SKELETON.points_ned_m, tight) == cfg
    assert window_for_uncertainty(cfg, CAM, T_far, SKELETON.points_ned_m, None) == cfg
    off = SearchConfig(window_sigmas=None)
    assert window_for_uncertainty(off, CAM, T_far, SKELETON.points_ned_m, P) == off
