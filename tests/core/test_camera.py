"""Projection against cv2.projectPoints, visibility and clipping."""

import cv2
import numpy as np
import pytest

from companion.core.camera import (
    CameraIntrinsics,
    clip_segment_near,
    clip_segment_rect,
    project_points,
    project_segment,
)
from companion.core.frames import Pose, look_at
from companion.errors import ValidationError

DISTORTED = CameraIntrinsics(640, 480, 500.0, 505.0, 321.0, 238.0, (-0.12, 0.03, 0.001, -0.0005, 0.0))


@pytest.mark.parametrize("cam", [CameraIntrinsics.from_fov(320, 240, 70.0), DISTORTED])
def test_matches_cv2_project_points(cam):
    rng = np.random.default_rng(1)
    T_cam_world = Pose.exp([0.1, -0.2, 0.05, 1.0, -2.0, 3.0])
    pts_cam = np.column_stack([rng.uniform(-3, 3, 200), rng.uniform(-2, 2, 200), rng.uniform(4, 20, 200)])
    pts_world = T_cam_world.inverse().apply(pts_cam)
    proj = project_points(cam, T_cam_world, pts_world)
    rvec, _ = cv2.Rodrigues(T_cam_world.R)
    ref, _ = cv2.projectPoints(pts_world.reshape(-1, 1, 3), rvec, T_cam_world.t, cam.K, cam.dist_array)
    ok = proj.in_front
    assert ok.mean() > 0.9
    assert np.allclose(proj.uv_px[ok], ref.reshape(-1, 2)[ok], atol=1e-6)


def test_visibility_flags():
    cam = CameraIntrinsics.from_fov(320, 240, 60.0)
    pts = np.array([[0, 0, 10.0], [0, 0, -10.0], [100.0, 0, 10.0], [0, 0, 0.05]])
    proj = project_points(cam, Pose.identity(), pts)
    assert proj.in_front.tolist() == [True, False, False, False]
    assert proj.in_image.tolist() == [True, False, False, False]
    assert np.all(np.isnan(proj.uv_px[1]))


def test_distortion_fold_back_is_not_visible():
    # Strong barrel distortion folds far-off-axis points back into the image: they must not be "in image".
    cam = CameraIntrinsics(640, 480, 400.0, 400.0, 320.0, 240.0, (-0.4, 0.0, 0.0, 0.0, 0.0))
    proj = project_points(cam, Pose.identity(), [[10.0, 0.0, 1.0]])
    assert not proj.in_image[0]


def test_near_plane_clipping():
    a, b = np.array([0.0, 0.0, -5.0]), np.array([0.0, 0.0, 5.0])
    c = clip_segment_near(a, b, 0.2)
    assert c is not None and c[0][2] == pytest.approx(0.2) and c[1][2] == 5.0
    assert clip_segment_near(a, np.array([1.0, 0, -1.0]), 0.2) is None


def test_rect_clipping():
    seg = clip_segment_rect(np.array([-10.0, 5.0]), np.array([30.0, 5.0]), 0, 0, 20, 10)
    assert seg is not None and np.allclose(seg[0], [0, 5]) and np.allclose(seg[1], [20, 5])
    assert clip_segment_rect(np.array([-10.0, -5.0]), np.array([-1.0, -1.0]), 0, 0, 20, 10) is None


def test_segment_crossing_behind_camera_projects_visible_part():
    """A tower passing beside and behind a close camera: only the part in front is drawn, correctly."""
    cam = CameraIntrinsics.from_fov(320, 240, 90.0)
    T_world_cam = look_at([0.0, -5.0, -20.0], [0.0, 0.0, -20.0])  # looking east at a vertical line 5 m away
    # Segment from far in front to behind the camera.
    a, b = np.array([0.0, 20.0, -20.0]), np.array([0.0, -30.0, -18.0])
    poly = project_segment(cam, T_world_cam.inverse(), a, b)
    assert poly is not None
    # Every drawn point lies on the true projection of the line (collinear with projected in-front points).
    T = T_world_cam.inverse()
    samples = np.linspace(0, 1, 50)[:, None] * (b - a) + a
    pr = project_points(cam, T, samples)
    good = pr.uv_px[pr.in_front]
    e, g = poly[-1] - poly[0], good - poly[0]
    d = (e[0] * g[:, 1] - e[1] * g[:, 0]) / np.linalg.norm(e)
    assert np.max(np.abs(d)) < 1e-6
    assert np.all(cam.in_image(poly, margin_px=1e-6))


def test_segment_entirely_behind_is_none():
    cam = CameraIntrinsics.from_fov(320, 240, 90.0)
    assert project_segment(cam, Pose.identity(), [0, 0, -5.0], [1, 1, -1.0]) is None


def test_distorted_segment_polyline_stays_in_image():
    poly = project_segment(DISTORTED, Pose.identity(), [-30.0, -1.0, 10.0], [30.0, 1.0, 10.0])
    assert poly is not None and len(poly) > 2
    assert np.all(DISTORTED.in_image(poly, margin_px=1e-6))


def test_scaled_intrinsics_preserve_rays():
    cam = CameraIntrinsics(640, 480, 500.0, 500.0, 319.5, 239.5)
    small = cam.scaled(320, 240)
    p = [[0.3, -0.2, 5.0]]
    a = project_points(cam, Pose.identity(), p).uv_px[0]
    b = project_points(small, Pose.identity(), p).uv_px[0]
    assert np.allclose((a + 0.5) / 2 - 0.5, b)


@pytest.mark.parametrize(
    "kwargs,match",
    [(dict(fx_px=-1.0), "focal"), (dict(width_px=0), "size"), (dict(dist=(0.1, 0.2, 0.3)), "coefficients")],
)
def test_bad_intrinsics(kwargs, match):
    base = dict(width_px=320, height_px=240, fx_px=300.0, fy_px=300.0, cx_px=160.0, cy_px=120.0)
    base.update(kwargs)
    with pytest.raises(ValidationError, match=match):
        CameraIntrinsics(**base)
