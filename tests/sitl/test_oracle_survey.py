"""The oracle perception under a survey error: it shows the TRUE turbine, as an error-free detector would.

The companion is given the surveyed turbine (moved by the survey's position error, its nacelle yaw off by a few
degrees); the camera sees the true one. An oracle that projected the surveyed skeleton through the true camera
pose told the graph the camera sat at the true pose relative to the *surveyed* turbine, wrong by the survey error
with 1 px sigmas (onshore_default realistic, 90 s: 2.44 m, NEES 15).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from companion.app.perception import OraclePerception, PerceptionConfig
from companion.core.heatmaps import LABEL_SIGMA_PX, point_channel, project_skeleton, render_heatmaps
from companion.core.skeleton import PointClass
from companion.io.frame_source import Frame
from sitl.fly import FlyOptions, fly
from sitl.scenario import load_scenario
from sitl.sim_camera import SimCamera

CI = str(Path(__file__).resolve().parents[1] / "fixtures" / "scenario_ci.toml")


def test_oracle_heatmaps_are_the_true_turbine_not_the_surveyed_one():
    sc = load_scenario(CI, errors="realistic")
    surveyed = sc.surveyed_turbine()
    assert np.linalg.norm(np.subtract(surveyed.base_ned_m, sc.turbine.base_ned_m)) > 0.3  # a survey error to see
    cam = SimCamera(sc)
    f = cam.frame_at(20_000_000)
    oracle = OraclePerception(PerceptionConfig(), sc.camera.intrinsics, surveyed.skeleton())
    heat = oracle.heatmaps(Frame(f.t_usec, 0, f.rgb, None, f.meta()), np.zeros((7, 240, 320), np.float32))
    cam_hm = oracle.cam
    true = render_heatmaps(project_skeleton(cam_hm, f.T_world_cam, sc.turbine.skeleton()), LABEL_SIGMA_PX)
    wrong = render_heatmaps(project_skeleton(cam_hm, f.T_world_cam, surveyed.skeleton()), LABEL_SIGMA_PX)
    assert np.abs(heat - true).max() < 1e-4
    hub = point_channel(PointClass.HUB)
    peak = np.unravel_index(np.argmax(heat[hub]), heat[hub].shape)
    peak_wrong = np.unravel_index(np.argmax(wrong[hub]), wrong[hub].shape)
    assert np.hypot(*np.subtract(peak, peak_wrong)) >= 2.0  # the bug's heatmaps are visibly elsewhere


def test_oracle_flight_under_a_survey_error_is_near_the_benign_one(tmp_path: Path):
    """The default scenario's first 8 s (its hub and blades in view): benign 0.14 m; realistic (2.2 m telemetry,
    the survey's 1-2 m in it) 0.46 m with the true turbine shown, 2.18 m (NEES 11) when the oracle showed the
    surveyed one."""

    def ape(errors: str) -> tuple[float, float]:
        opts = FlyOptions(offline=True, perception="oracle", duration_s=8.0, record=False, out_dir=tmp_path / errors,
                          errors=errors, plot=False)
        r = fly(opts)["ape_translation_rmse_m"]
        return r["estimate"], r["telemetry"]

    benign, _ = ape("benign")
    realistic, telemetry = ape("realistic")
    assert telemetry > 1.5  # the survey and GNSS errors are there
    assert realistic < benign + 0.5 and realistic < 0.35 * telemetry, (realistic, benign, telemetry)
