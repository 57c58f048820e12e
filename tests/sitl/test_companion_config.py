"""The companion config SITL writes for a scenario loads, carries the receiver class's datasheet accuracy (never
the simulated error's size) and the surveyed turbine (never the true one)."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from companion.errors import ConfigError
from companion.io.config import load_config
from sitl.companion_config import (
    ORACLE_MEASUREMENT_MODEL,
    RECEIVER_PRIOR_SIGMAS,
    parse_companion_set,
    telemetry_prior_sigmas,
    write_companion_config,
)
from sitl.scenario import load_scenario


@pytest.mark.parametrize("mode", ["cnn", "oracle"])
def test_generated_config_holds_the_receivers_accuracy_not_the_simulated_one(tmp_path: Path, mode: str) -> None:
    sc = load_scenario("hard_drift")  # 6 m / 6 deg of simulated drift
    path = write_companion_config(
        tmp_path / "c.toml",
        sc,
        mavlink_url="udpin://0.0.0.0:14550",
        camera_url="tcp://127.0.0.1:5600",
        perception_mode=mode,
    )
    g = load_config(path).graph
    std = RECEIVER_PRIOR_SIGMAS["standard"]
    assert g.telemetry_sigma_translation_m == std["telemetry_sigma_translation_m"] == 2.5
    assert g.telemetry_sigma_rotation_rad == pytest.approx(math.radians(3.0), abs=1e-5)
    # the same whatever the simulated error: only the receiver class decides
    big = replace(sc, errors=replace(sc.errors, position_drift_m=50.0, heading_drift_deg=20.0))
    path2 = write_companion_config(
        tmp_path / "c2.toml", big, mavlink_url="udpin://0.0.0.0:14550", camera_url="tcp://127.0.0.1:5600"
    )
    g2 = load_config(path2).graph
    assert (g2.telemetry_sigma_translation_m, g2.telemetry_sigma_rotation_rad) == (
        g.telemetry_sigma_translation_m,
        g.telemetry_sigma_rotation_rad,
    )
    if mode == "oracle":
        assert g.point_sigma_px == ORACLE_MEASUREMENT_MODEL["point_sigma_px"]


def test_rtk_receiver_gets_the_rtk_sigmas(tmp_path: Path) -> None:
    sc = load_scenario("onshore_default", errors="rtk")
    assert sc.errors.receiver == "rtk"
    path = write_companion_config(
        tmp_path / "c.toml", sc, mavlink_url="udpin://0.0.0.0:14550", camera_url="tcp://127.0.0.1:5600"
    )
    assert load_config(path).graph.telemetry_sigma_translation_m == 0.05
    with pytest.raises(ValueError, match="receiver"):
        telemetry_prior_sigmas("dgps")


def test_companion_gets_the_surveyed_turbine(tmp_path: Path) -> None:
    benign = load_scenario("onshore_default")
    real = load_scenario("onshore_default", errors="realistic")
    for sc, moved in ((benign, False), (real, True)):
        path = write_companion_config(
            tmp_path / f"{sc.error_profile}.toml", sc, mavlink_url="udpin://0.0.0.0:14550", camera_url="tcp://x:1"
        )
        t = load_config(path).turbine
        d = np.subtract(t.base_ned_m, sc.turbine.base_ned_m)
        dyaw = t.nacelle_yaw_deg - sc.turbine.nacelle_yaw_deg
        if moved:
            assert 0.01 < float(np.linalg.norm(d)) < 8.0 and 0.0 < abs(dyaw) < 10.0
            assert t.base_ned_m == pytest.approx(sc.surveyed_turbine().base_ned_m, abs=1e-9)
        else:
            assert float(np.linalg.norm(d)) == 0.0 and dyaw == 0.0
        assert t.tower_height_m == sc.turbine.tower_height_m and t.rotor_phase_deg == sc.turbine.rotor_phase_deg


def test_companion_set_overrides_reach_the_loaded_config(tmp_path: Path) -> None:
    extra = parse_companion_set([
        "graph.telemetry_correlation_s=none", "graph.prior_sigma_translation_m=1", "filter.fuse_keyframes=true",
        "search.window_sigmas=none", "camera.stream.latency_usec=5000",
    ])
    path = write_companion_config(tmp_path / "c.toml", load_scenario("onshore_default"),
                                  mavlink_url="udpin://0.0.0.0:14550", camera_url="tcp://127.0.0.1:5600", extra=extra)
    cfg = load_config(path)
    assert cfg.graph.telemetry_correlation_s is None and cfg.graph.prior_sigma_translation_m == 1.0
    assert cfg.graph.telemetry_sigma_translation_m == 2.5  # sitl's own keys of the section are kept
    assert cfg.filter.fuse_keyframes is True and cfg.search.window_sigmas is None
    assert cfg.stream.latency_usec == 5000
    with pytest.raises(ConfigError, match="SECTION.KEY=VALUE"):
        parse_companion_set(["prior_sigma_translation_m=1"])
    bad = write_companion_config(tmp_path / "b.toml", load_scenario("onshore_default"), mavlink_url="udpin://0.0.0.0:1",
                                 camera_url="tcp://127.0.0.1:5600", extra=parse_companion_set(["graph.no_such_key=1"]))
    with pytest.raises(ConfigError, match="no_such_key"):
        load_config(bad)


def test_survey_class_sets_only_the_nacelle_yaw_sigma(tmp_path: Path) -> None:
    """benign's description is the turbine (exact: no nacelle yaw uncertainty); the other profiles' turbine is
    surveyed (a nacelle yaw known to a few degrees): the class, never the simulated survey error's size."""
    got = {}
    for profile in ("benign", "realistic", "harsh", "rtk"):
        path = write_companion_config(tmp_path / f"{profile}.toml", load_scenario("onshore_default", errors=profile),
                                      mavlink_url="udpin://0.0.0.0:14550", camera_url="tcp://127.0.0.1:5600")
        got[profile] = load_config(path).graph.nacelle_yaw_sigma_deg
    assert got == {"benign": None, "realistic": 3.0, "harsh": 3.0, "rtk": 3.0}
