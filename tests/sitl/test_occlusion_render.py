"""Oracle for :func:`companion.core.occlusion.occluded_line_samples`: the renderer's part mask.

Every tower sample whose silhouette the rendered image shows cut by a blade must be marked hidden, and a
tower sample with no blade anywhere near it in the image must not be.
"""

from __future__ import annotations

import numpy as np
import pytest

from companion.core.camera import CameraIntrinsics, project_points
from companion.core.frames import look_at
from companion.core.occlusion import occluded_line_samples
from companion.core.skeleton import TurbineModel
from sitl.render import Part, render

CAM = CameraIntrinsics(320, 240, 160.0, 160.0, 159.5, 119.5)
TURBINE = TurbineModel(nacelle_yaw_deg=0.0, rotor_phase_deg=60.0)  # a blade parked pointing down


@pytest.mark.parametrize("eye", [(40.0, 0.0, -50.0), (40.0, 3.0, -45.0), (35.0, -4.0, -50.0)])
def test_tower_samples_cut_by_the_blade_in_the_image_are_marked(eye: tuple[float, float, float]) -> None:
    T_world_cam = look_at(eye, (0.0, 0.0, eye[2] + 12.0))  # looking a little down: the lower tower too
    part = render(TURBINE, CAM, T_world_cam, camera_effects=False).part_mask
    sk = TURBINE.skeleton(60, 3, 20)
    X, line, _ = sk.line_samples()
    tower = np.flatnonzero(line == 0)
    hidden = occluded_line_samples(CAM, T_world_cam, sk.points_ned_m, TURBINE.appearance, line, X, 0.0)
    pr = project_points(CAM, T_world_cam.inverse(), X[tower])
    a = TURBINE.appearance
    cut, clear = 0, 0
    for k, (u, v), z, fr in zip(tower, pr.uv_px, pr.depth_m, X[tower, 2] / sk.points_ned_m[1, 2], strict=True):
        row = int(round(v))
        if not (0 <= row < CAM.height_px) or not 0 <= u < CAM.width_px:
            continue
        half = 0.5 * (a.tower_base_diameter_m + (a.tower_top_diameter_m - a.tower_base_diameter_m) * fr) * 160.0 / z
        lo, hi = int(np.floor(u - half)), int(np.ceil(u + half)) + 1
        if np.any(part[row, max(lo, 0) : hi] == Part.BLADE):
            cut += 1
            assert hidden[k], f"tower sample at ({u:.1f}, {v:.1f}) px is cut by the blade but not marked"
        elif not np.any(part[max(row - 15, 0) : row + 16, max(lo - 15, 0) : hi + 15] == Part.BLADE):
            clear += 1
            assert not hidden[k], f"tower sample at ({u:.1f}, {v:.1f}) px has no blade near it but is marked"
    assert cut >= 10 and clear >= 5  # the views do show both
