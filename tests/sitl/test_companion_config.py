"""The companion config SITL writes for a scenario loads, and carries the scenario's GPS/IMU accuracy."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import pytest

from companion.io.config import load_config
from sitl.companion_config import ORACLE_MEASUREMENT_MODEL, telemetry_prior_sigmas, write_companion_config
from sitl.scenario import load_scenario


@pytest.mark.parametrize("mode", ["cnn", "oracle"])
def test_generated_config_holds_the_scenarios_telemetry_accuracy(tmp_path: Path, mode: str) -> None:
    sc = load_scenario("hard_drift")
    path = write_companion_config(
        tmp_path / "c.toml",
        sc,
        mavlink_url="udpin://0.0.0.0:14550",
        camera_url="tcp://127.0.0.1:5600",
        perception_mode=mode,
    )
    g = load_config(path).graph
    e = sc.errors
    assert g.telemetry_sigma_translation_m == pytest.approx(math.hypot(e.position_drift_m, e.gps_noise_m), abs=1e-3)
    assert g.telemetry_sigma_rotation_rad == pytest.approx(math.radians(e.heading_drift_deg), abs=1e-5)
    if mode == "oracle":
        assert g.point_sigma_px == ORACLE_MEASUREMENT_MODEL["point_sigma_px"]


def test_error_free_scenario_still_gets_a_valid_prior() -> None:
    e = replace(load_scenario("onshore_default").errors, position_drift_m=0.0, gps_noise_m=0.0, heading_drift_deg=0.0)
    s = telemetry_prior_sigmas(e)
    assert s["telemetry_sigma_translation_m"] > 0 and s["telemetry_sigma_rotation_rad"] > 0
