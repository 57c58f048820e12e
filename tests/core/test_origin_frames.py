"""core.origin: origin comparison and the turbine's base about a reported origin (pymap3d, WGS-84)."""

from __future__ import annotations

import numpy as np
import pytest

from companion.core.frames import GeodeticPoint, geodetic_to_ned, ned_to_geodetic
from companion.core.origin import OriginConfig, TurbineSite, origin_distance_m, reexpress_ned_m, same_origin
from companion.errors import ValidationError

HOME = GeodeticPoint(53.5506, 8.5867, 5.0)


def test_one_message_rounding_is_the_same_origin_a_real_move_is_not() -> None:
    rounded = GeodeticPoint(HOME.lat_deg + 1e-7, HOME.lon_deg - 1e-7, HOME.alt_m + 0.001)  # GPS_GLOBAL_ORIGIN's step
    assert same_origin(HOME, rounded)
    moved = ned_to_geodetic((0.3, 0.0, 0.0), HOME)
    assert not same_origin(HOME, moved)
    assert origin_distance_m(HOME, moved) == pytest.approx(0.3, abs=1e-6)


def test_a_geodetic_base_lands_where_it_is_about_any_origin() -> None:
    base = ned_to_geodetic((60.0, 20.0, 0.0), HOME)
    site = TurbineSite(base_geodetic=base)
    other = ned_to_geodetic((25.0, -18.0, 1.0), HOME)
    np.testing.assert_allclose(site.base_about(HOME), [60.0, 20.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(site.base_about(other), [35.0, 38.0, -1.0], atol=1e-3)


def test_a_local_base_follows_the_origin_it_was_given_about() -> None:
    site = TurbineSite(base_ned_m=(60.0, 20.0, 0.0))  # no [home]: about the run's first origin
    moved = ned_to_geodetic((25.0, -18.0, 0.0), HOME)
    np.testing.assert_allclose(site.base_about(HOME), [60.0, 20.0, 0.0])
    np.testing.assert_allclose(site.base_about(moved, first_origin=HOME), [35.0, 38.0, 0.0], atol=1e-3)
    with_home = TurbineSite(base_ned_m=(60.0, 20.0, 0.0), reference=HOME)
    np.testing.assert_allclose(with_home.base_about(moved, first_origin=moved), [35.0, 38.0, 0.0], atol=1e-3)
    p = reexpress_ned_m(np.array([60.0, 20.0, 0.0]), HOME, moved)
    np.testing.assert_allclose(p, geodetic_to_ned(ned_to_geodetic((60.0, 20.0, 0.0), HOME), moved))


def test_bad_sites_and_settings_are_refused() -> None:
    with pytest.raises(ValidationError):
        TurbineSite()
    with pytest.raises(ValidationError):
        TurbineSite(base_geodetic=HOME, base_ned_m=(0.0, 0.0, 0.0))
    with pytest.raises(ValidationError, match="home_mismatch_warn_m"):
        OriginConfig(home_mismatch_warn_m=0.0)
    with pytest.raises(ValidationError, match="retry_interval_s"):
        OriginConfig(retry_interval_s=0.0)
