"""Heatmap channel semantics: the paper's recipe for labels and priors."""

import numpy as np
import pytest

from companion.core.camera import CameraIntrinsics
from companion.core.frames import look_at
from companion.core.heatmaps import (
    CHANNEL_NAMES,
    LABEL_SIGMA_PX,
    affine_perturb,
    jitter_landmarks,
    line_channel,
    perturb_pose,
    point_channel,
    prior_from_pose,
    project_skeleton,
    projected_from_landmarks,
    render_heatmaps,
)
from companion.core.skeleton import LineClass, PointClass, TurbineModel

CAM = CameraIntrinsics.from_fov(320, 240, 70.0)
MODEL = TurbineModel(nacelle_yaw_deg=180.0)
SK = MODEL.skeleton()
WHOLE = look_at([-140.0, 10.0, -50.0], [0.0, 0.0, -50.0])


def test_channels_and_ranges():
    h = render_heatmaps(project_skeleton(CAM, WHOLE, SK))
    assert h.shape == (7, 240, 320) and h.dtype == np.float32
    assert len(CHANNEL_NAMES) == 7 and CHANNEL_NAMES[0] == "line_tower" and CHANNEL_NAMES[-1] == "point_tip"
    assert np.allclose(h.max(axis=(1, 2)), 1.0) and h.min() >= 0.0


def test_point_peaks_at_sub_pixel_landmarks():
    proj = project_skeleton(CAM, WHOLE, SK)
    h = render_heatmaps(proj, LABEL_SIGMA_PX)
    for idx, cls in ((0, PointClass.BASE), (1, PointClass.TOP), (2, PointClass.HUB)):
        ch = h[point_channel(cls)]
        v, u = np.unravel_index(np.argmax(ch), ch.shape)
        assert np.hypot(u - proj.points_uv_px[idx, 0], v - proj.points_uv_px[idx, 1]) <= 1.0
    # all three tips in one channel: each tip location is a local max close to 1
    tips = h[point_channel(PointClass.TIP)]
    for uv in proj.points_uv_px[3:][proj.points_in_image[3:]]:
        assert tips[int(round(uv[1])), int(round(uv[0]))] > 0.9


def test_blur_sigma_matches_recipe():
    proj = projected_from_landmarks(
        np.array([[160.0, 120.0]] + [[np.nan, np.nan]] * 5), np.array([1, 0, 0, 0, 0, 0], bool), 320, 240
    )
    for sigma in (5.0, 20.0):
        ch = render_heatmaps(proj, sigma)[point_channel(PointClass.BASE)]
        row = ch[120]
        # Gaussian: value at 1 sigma is exp(-1/2) of the peak
        assert row[160 + int(sigma)] == pytest.approx(np.exp(-0.5), abs=0.03)


def test_off_image_points_leave_channel_empty_and_lines_clipped():
    # Close view of the tower only: hub, tips and base outside the image.
    T = look_at([-12.0, 0.0, -40.0], [0.0, 0.0, -40.0])
    proj = project_skeleton(CAM, T, SK)
    h = render_heatmaps(proj)
    assert h[line_channel(LineClass.TOWER)].max() == 1.0
    assert h[point_channel(PointClass.HUB)].max() == 0.0
    assert h[point_channel(PointClass.BASE)].max() == 0.0
    seg = proj.lines_uv_px[0]
    assert seg is not None and np.all(CAM.in_image(seg, 1e-6))


def test_turbine_behind_camera_gives_empty_stack():
    T = look_at([-140.0, 0.0, -50.0], [-300.0, 0.0, -50.0])
    h = render_heatmaps(project_skeleton(CAM, T, SK))
    assert h.max() == 0.0


def test_affine_prior_is_displaced_and_wider():
    rng = np.random.default_rng(0)
    proj = project_skeleton(CAM, WHOLE, SK)
    moved = affine_perturb(proj, rng)
    assert not np.allclose(moved.points_uv_px, proj.points_uv_px)
    prior = render_heatmaps(moved, 20.0)
    label = render_heatmaps(proj, 5.0)
    assert (prior[line_channel(LineClass.TOWER)] > 0.5).sum() > 2 * (label[line_channel(LineClass.TOWER)] > 0.5).sum()


def test_landmark_jitter_moves_each_landmark_and_line_by_its_own_offset():
    proj = project_skeleton(CAM, WHOLE, SK)
    assert jitter_landmarks(proj, np.random.default_rng(0), 0.0) is proj
    moved = jitter_landmarks(proj, np.random.default_rng(0), 4.0)
    d = moved.points_uv_px - proj.points_uv_px
    vis = proj.points_in_image
    assert np.all(np.linalg.norm(d[vis], axis=1) > 0) and np.all(np.linalg.norm(d[vis], axis=1) < 25)
    assert np.ptp(d[vis], axis=0).max() > 1.0  # not one rigid shift
    offsets = []
    for seg, new in zip(proj.lines_uv_px, moved.lines_uv_px, strict=True):
        inner = seg is not None and bool(np.all((seg > 25) & (seg < np.array([CAM.width_px, CAM.height_px]) - 25)))
        if not inner:  # a line that runs to the image border is re-clipped there
            continue
        assert new is not None and seg.shape == new.shape
        off = new - seg
        assert np.allclose(off, off[0], atol=1e-9) and np.linalg.norm(off[0]) > 0  # the line moves rigidly
        offsets.append(off[0])
    assert len(offsets) >= 2 and len({tuple(np.round(o, 6)) for o in offsets}) == len(offsets)  # own offsets
    # far off the image, a landmark stops counting as in the image
    far = jitter_landmarks(proj, np.random.default_rng(1), 5000.0)
    assert far.points_in_image.sum() < vis.sum()


def test_prior_from_perturbed_pose_is_close_to_truth():
    rng = np.random.default_rng(3)
    T_noisy = perturb_pose(WHOLE, rng, 1.0, 1.0)
    prior = prior_from_pose(CAM, T_noisy, SK)
    label = render_heatmaps(project_skeleton(CAM, WHOLE, SK))
    hub = point_channel(PointClass.HUB)
    v1, u1 = np.unravel_index(np.argmax(prior[hub]), prior[hub].shape)
    v2, u2 = np.unravel_index(np.argmax(label[hub]), label[hub].shape)
    assert 0 < np.hypot(u1 - u2, v1 - v2) < 30


def test_render_at_other_resolution_scales_coordinates():
    proj = project_skeleton(CAM, WHOLE, SK)
    small = render_heatmaps(proj, 2.5, width_px=160, height_px=120)
    ch = small[point_channel(PointClass.HUB)]
    v, u = np.unravel_index(np.argmax(ch), ch.shape)
    uv = (proj.points_uv_px[2] + 0.5) / 2 - 0.5
    assert np.hypot(u - uv[0], v - uv[1]) <= 1.0
