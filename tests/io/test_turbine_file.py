"""Turbine TOML files."""

from pathlib import Path

import numpy as np
import pytest

from companion.core.frames import GeodeticPoint, ned_to_geodetic
from companion.errors import ConfigError
from companion.io.turbine_file import load_turbine


def test_geodetic_base_converted_about_home(tmp_path: Path):
    home = GeodeticPoint(56.0, 9.0, 40.0)
    g = ned_to_geodetic([100.0, -30.0, 2.0], home)
    p = tmp_path / "t.toml"
    p.write_text(
        f"""[turbine]
tower_height_m = 80.0
nacelle_yaw_deg = 10.0
blade_length_m = 40.0
[turbine.base_geodetic]
lat_deg = {g.lat_deg!r}
lon_deg = {g.lon_deg!r}
alt_m = {g.alt_m!r}
"""
    )
    m = load_turbine(p, home)
    assert np.allclose(m.base_ned_m, [100.0, -30.0, 2.0], atol=1e-4)
    with pytest.raises(ConfigError, match="home"):
        load_turbine(p)


@pytest.mark.parametrize(
    "body,match",
    [
        ("tower_height_m = 80.0\nnacelle_yaw_deg = 0.0\n", "turbine.blade_length_m: missing"),
        ("tower_height_m = 'tall'\nnacelle_yaw_deg = 0.0\nblade_length_m = 40.0\n", "turbine.tower_height_m: expected"),
        (
            "tower_height_m = 80.0\nnacelle_yaw_deg = 0.0\nblade_length_m = 40.0\ncolour = 1\n",
            "turbine.colour: unknown",
        ),
        ("tower_height_m = 30.0\nnacelle_yaw_deg = 0.0\nblade_length_m = 40.0\n", "blade_length_m"),
        ("tower_height_m = 80.0\nnacelle_yaw_deg = 0.0\nblade_length_m = 40.0\nbase_ned_m = [1, 2]\n", "base_ned_m"),
    ],
)
def test_bad_files(tmp_path: Path, body: str, match: str):
    p = tmp_path / "bad.toml"
    p.write_text("[turbine]\n" + body)
    with pytest.raises(ConfigError, match=match) as ei:
        load_turbine(p)
    assert str(p) in str(ei.value)


def test_invalid_toml(tmp_path: Path):
    p = tmp_path / "x.toml"
    p.write_text("[turbine\n")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_turbine(p)
