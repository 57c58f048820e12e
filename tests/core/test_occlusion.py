"""Which line samples a nearer body hides: the blade parked pointing down in front of (or behind) the tower."""

from __future__ import annotations

import numpy as np

from companion.core.camera import CameraIntrinsics
from companion.core.frames import look_at
from companion.core.occlusion import occluded_line_samples
from companion.core.skeleton import TurbineModel

CAM = CameraIntrinsics(320, 240, 160.0, 160.0, 159.5, 119.5)
#: Rotor facing north (+x), blade 2 (tip point 4, line 3) pointing straight down in front of the tower.
TURBINE = TurbineModel(nacelle_yaw_deg=0.0, rotor_phase_deg=60.0)
SKELETON = TURBINE.skeleton(30, 3, 20)
POINTS = SKELETON.points_ned_m
X, LINE, FRACTION = SKELETON.line_samples()
TOWER, DOWN_BLADE = 0, 3
TIP_DOWN_Z = POINTS[4, 2]


def _occluded(eye, target=(0.0, 0.0, -50.0), margin_px: float = 2.0):
    return occluded_line_samples(CAM, look_at(eye, target), POINTS, TURBINE.appearance, LINE, X, margin_px)


def test_the_down_blade_hides_the_tower_behind_it_not_below_its_tip():
    # the set-up: the blade hangs below the hub, in front of the tower (the rotor's tilt moves its tip forward)
    assert abs(POINTS[4, 1]) < 1e-9 and POINTS[4, 0] >= POINTS[2, 0] > POINTS[0, 0]
    occ = _occluded([40.0, 0.0, -50.0])  # upwind, in front of the rotor, looking at the tower
    tower = LINE == TOWER
    behind_blade = tower & (X[:, 2] < TIP_DOWN_Z) & (X[:, 2] > POINTS[1, 2] + 3.0)
    below_tip = tower & (X[:, 2] > TIP_DOWN_Z + 8.0)
    assert occ[behind_blade].all()
    assert not occ[below_tip].any()
    assert not occ[LINE == DOWN_BLADE].any()  # the nearer body stays
    assert not occ[(LINE >= 2)].any()  # the blades meet at the hub and are in front: none hidden


def test_seen_from_behind_the_tower_hides_the_blade():
    occ = _occluded([-40.0, 0.0, -50.0])  # downwind: the tower is nearer than the rotor
    assert occ[(LINE == DOWN_BLADE) & (FRACTION < 0.9)].all()
    assert not occ[LINE == TOWER].any()


def test_a_view_from_the_side_hides_nothing_and_the_margin_widens_the_reach():
    side = _occluded([10.0, 60.0, -50.0])  # from the east: the blade is nearer, but 5-8 m beside the tower
    assert not side[LINE == TOWER].any()
    tight, wide = _occluded([40.0, 0.0, -50.0], margin_px=0.0), _occluded([40.0, 0.0, -50.0], margin_px=30.0)
    below_tip = (LINE == TOWER) & (X[:, 2] > TIP_DOWN_Z + 4.0) & (X[:, 2] < TIP_DOWN_Z + 9.0)
    assert not tight[below_tip].any() and wide[below_tip].all()
    assert np.all(wide >= tight)


def test_samples_behind_the_camera_and_empty_input():
    eye = [10.0, 0.0, -50.0]  # between the hub and the tower: the tower is behind, looking north
    occ = occluded_line_samples(CAM, look_at(eye, [60.0, 0.0, -50.0]), POINTS, TURBINE.appearance, LINE, X, 2.0)
    assert not occ[LINE == TOWER].any()
    none = occluded_line_samples(
        CAM, look_at(eye, [0.0, 0.0, -50.0]), POINTS, TURBINE.appearance, np.zeros(0, int), np.zeros((0, 3)), 2.0
    )
    assert none.shape == (0,)


def test_nearer_too_marks_the_blade_in_front_of_the_tower_and_nothing_else():
    front = occluded_line_samples(
        CAM, look_at([40.0, 0.0, -50.0], [0.0, 0.0, -50.0]), POINTS, TURBINE.appearance, LINE, X, 2.0,
        nearer_too=True,
    )  # fmt: skip
    hidden_only = _occluded([40.0, 0.0, -50.0])
    assert np.all(front >= hidden_only)  # a superset
    assert front[(LINE == DOWN_BLADE) & (FRACTION > 0.1)].all()  # below the tower top it hangs before the tower
    assert not front[(LINE == 2) | (LINE == 4)].any()  # the other blades have nothing behind them
    side = occluded_line_samples(
        CAM, look_at([10.0, 60.0, -50.0], [0.0, 0.0, -50.0]), POINTS, TURBINE.appearance, LINE, X, 2.0,
        nearer_too=True,
    )  # fmt: skip
    assert not side[(LINE == TOWER) | (LINE == DOWN_BLADE)].any()
