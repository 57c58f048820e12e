"""Edge refinement on the synthetic camera's images: biased line heatmaps are pulled back onto the bodies.

The heatmaps are the error-free ones shifted by (1.5, 1.0) heatmap pixels, a bias of the size the shipped
network shows in flight; the image is the renderer's, with its shading, sky, ground and camera effects.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from companion.core.camera import project_points
from companion.core.edges import EdgeConfig, body_width_range_m, prepare_gray, refine_lines
from companion.core.heatmaps import LABEL_SIGMA_PX, project_skeleton, render_heatmaps
from companion.core.search import SearchConfig, find_correspondences
from sitl.scenario import load_scenario
from sitl.sim_camera import SimCamera


@pytest.fixture(scope="module")
def scene():
    sc = load_scenario("onshore_default")
    return sc, SimCamera(sc)


@pytest.mark.parametrize("t_s", [1.0, 85.0])  # the approach and the return: tower and blades at 30-70 m
def test_refined_tower_and_blade_samples_sit_on_the_true_lines(scene, t_s: float):
    sc, simcam = scene
    cam = sc.camera.intrinsics
    cam_hm = cam.scaled(320, 240)
    search = SearchConfig()
    sk = sc.turbine.skeleton(search.s_tower, search.s_hub, search.s_blade)
    f = simcam.frame_at(int(t_s * 1e6))
    T = f.T_world_cam
    hm = render_heatmaps(project_skeleton(cam_hm, T, sk), LABEL_SIGMA_PX)
    shift = np.float32([[1, 0, 1.5], [0, 1, 1.0]])
    biased = np.stack([cv2.warpAffine(h, shift, (320, 240)) for h in hm])
    corr = find_correspondences(biased, cam_hm, T, sk, search)
    cfg = EdgeConfig(enabled=True)
    widths = body_width_range_m(sc.turbine.appearance, sk.points_ned_m, corr.line_index, corr.line_world_ned_m)
    out, moved = refine_lines(prepare_gray(f.rgb, cfg), cam, cam_hm, corr, T, widths, cfg)

    truth = project_points(cam_hm, T.inverse(), corr.line_world_ned_m).uv_px
    before = np.sum((np.asarray(corr.line_uv_px) - truth) * corr.line_normal_px, axis=1)
    after = np.sum((np.asarray(out.line_uv_px) - truth) * corr.line_normal_px, axis=1)
    tower = np.asarray(corr.line_index) == 0
    assert moved[tower].mean() > 0.8  # the tower is seen against sky and ground all along
    assert np.sqrt(np.mean(before[tower] ** 2)) > 1.2
    assert np.sqrt(np.mean(after[moved & tower] ** 2)) < 0.6
    assert np.sqrt(np.mean(after[moved] ** 2)) < 0.6  # every refined sample, blades included
    # the tower-top-to-hub line is never moved (the nacelle's middle is not on it)
    assert not moved[np.asarray(corr.line_index) == 1].any()
