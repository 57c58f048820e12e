"""Skeleton geometry for both example turbines."""

import numpy as np
import pytest

from companion.core.skeleton import LINE_CLASSES, LINES, LineClass, TurbineModel
from companion.errors import ValidationError
from companion.io.turbine_file import load_turbine


@pytest.mark.parametrize("name,hub_h,blade", [("onshore", 80.0, 45.0), ("offshore", 110.0, 80.0)])
def test_example_turbines(name, hub_h, blade):
    m = load_turbine(name)
    sk = m.skeleton()
    base, top, hub, *tips = sk.points_ned_m
    assert -hub[2] == pytest.approx(hub_h, abs=0.5)  # hub height above the base (z down)
    assert np.linalg.norm(top - base) == pytest.approx(m.tower_height_m)
    for tip in tips:
        assert np.linalg.norm(tip - hub) == pytest.approx(blade)
        # tips lie in the rotor plane (perpendicular to the rotor axis)
        assert abs(np.dot(tip - hub, m.rotor_axis_ned)) < 1e-9
    # 120 deg between blades
    d = [(t - hub) / blade for t in tips]
    for i in range(3):
        assert np.degrees(np.arccos(np.dot(d[i], d[(i + 1) % 3]))) == pytest.approx(120.0)
    # hub is in front of the tower along the nacelle yaw, horizontally at the overhang
    yaw = np.radians(m.nacelle_yaw_deg)
    assert np.allclose((hub - top)[:2], m.hub_overhang_m * np.array([np.cos(yaw), np.sin(yaw)]))


def test_rotor_phase_zero_points_blade_one_up_and_clockwise_from_front():
    m = TurbineModel(nacelle_yaw_deg=0.0, rotor_tilt_deg=0.0, rotor_phase_deg=0.0)
    hub = m.skeleton().points_ned_m[2]
    tip1 = m.skeleton().points_ned_m[3]
    assert np.allclose((tip1 - hub) / m.blade_length_m, [0, 0, -1])
    # Rotor faces north; a viewer north of it looks south; their right hand is west (-east).
    m90 = TurbineModel(nacelle_yaw_deg=0.0, rotor_tilt_deg=0.0, rotor_phase_deg=90.0)
    d = (m90.skeleton().points_ned_m[3] - hub) / m.blade_length_m
    assert np.allclose(d, [0, -1, 0], atol=1e-12)


def test_line_samples_counts_and_positions():
    sk = TurbineModel().skeleton(s_tower=7, s_hub=2, s_blade=5)
    pts, idx, frac = sk.line_samples()
    assert len(pts) == 7 + 2 + 3 * 5
    for li, (i, j) in enumerate(LINES):
        sel = idx == li
        a, b = sk.points_ned_m[i], sk.points_ned_m[j]
        assert np.allclose(pts[sel], a + frac[sel, None] * (b - a))
        assert np.all((frac[sel] > 0) & (frac[sel] < 1))
    assert [c for c in LINE_CLASSES].count(LineClass.BLADE) == 3


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(tower_height_m=-1.0), "tower_height_m"),
        (dict(blade_length_m=90.0), "blade_length_m"),
        (dict(rotor_tilt_deg=40.0), "rotor_tilt_deg"),
        (dict(base_ned_m=(0.0, float("nan"), 0.0)), "finite"),
    ],
)
def test_invalid_parameters(kwargs, match):
    with pytest.raises(ValidationError, match=match):
        TurbineModel(**kwargs)
