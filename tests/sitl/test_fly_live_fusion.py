"""`sitl fly --fusion C` live: the mock PX4 fuses every estimate the real `companion run` sends over MAVSDK, with
GNSS lon/lat off (deploy/PX4.md's profile C), so its horizontal position comes from the app alone."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sitl.fly import FlyOptions, fly

SCENARIO = Path(__file__).resolve().parents[1] / "fixtures" / "scenario_ci.toml"


@pytest.mark.slow
def test_live_closed_loop_in_profile_c(tmp_path: Path) -> None:
    fly(FlyOptions(scenario=str(SCENARIO), out_dir=tmp_path, perception="oracle", duration_s=15.0, fusion="C",
                   record=False, plot=False))
    r = json.loads((tmp_path / "report.json").read_text())
    ap = r["autopilot_fused"]
    print("estimate", r["ape_translation_rmse_m"], r["ape_rotation_rmse_deg"], "autopilot", ap)
    assert r["fusion"] == "C" and r["companion_exit_code"] == 0
    assert ap["fusion_stats"]["position_accepted"] > 100 and ap["position_resets"] >= 1
    # live, so CPU-dependent (0.28-0.30 m seen; 0.304 m in one full-suite run): the offline closed-loop test is the
    # deterministic reference, this one guards against the double counting (1.79 m before the anchor)
    assert r["ape_translation_rmse_m"]["estimate"] < 0.4 and r["ape_rotation_rmse_deg"]["estimate"] < 0.5
    assert ap["horizontal_max_after_10s_m"] < 0.5  # the autopilot follows the app, and the app stays right
    assert r["covariance_consistency"]["beyond_3sigma"] == 0
