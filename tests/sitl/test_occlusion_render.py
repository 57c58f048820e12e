"""Oracle for :func:`companion.core.occlusion.occluded_line_samples`: the renderer's part mask.

A tower sample where the rendered image shows a blade instead of the tower must be marked hidden; one where
the image shows the tower, with no blade anywhere near, must not be.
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


@pytest.mark.parametrize("eye", [(40.0, 0.0, -50.0), (40.0, 3.0, -45.0), (35.0, -2.0, -50.0), (30.0, 1.5, -60.0)])
def test_tower_samples_the_image_shows_behind_a_blade_are_marked(eye: tuple[float, float, float]) -> None:
    T_world_cam = look_at(eye, (0.0, 0.0, eye[2] + 12.0))  # looking a little down: the lower tower too
    part = render(TURBINE, CAM, T_world_cam, camera_effects=False).part_mask
    sk = TURBINE.skeleton(60, 3, 20)
    X, line, _ = sk.line_samples()
    tower = np.flatnonzero(line == 0)
    hidden = occluded_line_samples(CAM, T_world_cam, sk.points_ned_m, TURBINE.appearance, line, X, 0.0)
    uv = project_points(CAM, T_world_cam.inverse(), X[tower]).uv_px
    behind, clear = 0, 0
    for k, (u, v) in zip(tower, uv, strict=True):
        r, c = int(round(v)), int(round(u))
        if not (2 <= r < CAM.height_px - 2 and 2 <= c < CAM.width_px - 2):
            continue
        if np.all(part[r - 2 : r + 3, c - 2 : c + 3] == Part.BLADE):  # 2 px inside the blade's silhouette
            behind += 1
            assert hidden[k], f"the image shows a blade at tower sample ({u:.1f}, {v:.1f}) px, not marked"
        elif part[r, c] == Part.TOWER and not np.any(part[r - 12 : r + 13, c - 12 : c + 13] == Part.BLADE):
            clear += 1
            assert not hidden[k], f"the image shows the tower clear at ({u:.1f}, {v:.1f}) px, but marked"
    assert behind >= 5 and clear >= 5  # the views do show both
