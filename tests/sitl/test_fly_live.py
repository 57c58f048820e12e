"""`sitl fly` end to end: mock PX4 over real MAVLink/UDP, the camera stream, `companion run` as a subprocess
talking through the real MAVSDK library, the session MCAP log read back, TUM files read by evo."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from sitl.fly import FlyOptions, fly

SCENARIO = Path(__file__).resolve().parents[1] / "fixtures" / "scenario_ci.toml"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("fly_live")
    fly(FlyOptions(scenario=str(SCENARIO), out_dir=out, perception="oracle", duration_s=8.0, plot=False))
    return out


@pytest.mark.slow
def test_report_fields_and_improvement(run_dir: Path):
    r = json.loads((run_dir / "report.json").read_text())
    for key in ("ape_translation_rmse_m", "ape_rotation_rmse_deg"):
        assert set(r[key]) >= {"telemetry", "estimate"}
    assert r["vision_messages_received"] > 100
    # a steady loop, not one tied to the keyframes (~3 Hz); its speed is a goal of `./dev fly`, not a test
    # (the guide: no timing asserts; 21-30 Hz measured here depending on the machine's load)
    assert r["publish_rate_hz"] > 10.0
    assert 0.5 < r["sending_fraction"] <= 1.0  # oracle heatmaps: tracking from the first second on
    assert r["keyframes"] > 5
    assert r["keyframe_latency_ms"]["p50"] is not None
    assert r["companion_exit_code"] == 0  # clean shutdown on SIGINT
    assert r["estimates_rejected_frame"] == 0  # every estimate was a VISION_POSITION_ESTIMATE (local NED)
    assert r["camera_prerendered_frames"] == 81  # 8 s at 10 fps, rendered before the clock started
    t = r["ape_translation_rmse_m"]
    assert t["estimate"] < t["telemetry"]


@pytest.mark.slow
def test_tum_files_load_in_evo(run_dir: Path):
    from evo.core import metrics, sync
    from evo.tools import file_interface

    gt = file_interface.read_tum_trajectory_file(str(run_dir / "groundtruth.tum"))
    est = file_interface.read_tum_trajectory_file(str(run_dir / "estimate.tum"))
    gt_s, est_s = sync.associate_trajectories(gt, est, max_diff=0.02)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((gt_s, est_s))
    r = json.loads((run_dir / "report.json").read_text())
    # evo (nearest-stamp association) agrees with our scoring (exact ground truth per stamp) within a few cm
    assert ape.get_statistic(metrics.StatisticsType.rmse) == pytest.approx(
        r["ape_translation_rmse_m"]["estimate"], abs=0.05
    )


@pytest.mark.slow
def test_session_log_has_the_channels(run_dir: Path):
    from companion.io import log_schema as ls
    from companion.io.mcap_read import list_channels

    channels = list_channels(run_dir / "session.mcap")
    topics = set(channels)
    expected = {
        ls.TOPIC_CAMERA_IMAGE,
        ls.TOPIC_CNN_HEATMAPS,
        ls.TOPIC_CNN_PRIOR,
        ls.TOPIC_SEARCH_ANNOTATIONS,
        ls.TOPIC_POSE_TELEMETRY,
        ls.TOPIC_POSE_OPTIMISED,
        ls.TOPIC_POSE_PUBLISHED,
        ls.TOPIC_POSE_GROUNDTRUTH,
        ls.TOPIC_SCENE_TURBINE,
        ls.TOPIC_HEALTH,
        ls.TOPIC_ESTIMATE_SENT,
        ls.TOPIC_KEYFRAME,
    }
    assert expected <= topics
    assert channels[ls.TOPIC_CAMERA_IMAGE] == "foxglove.CompressedImage"
    assert channels[ls.TOPIC_POSE_PUBLISHED] == "foxglove.PoseInFrame"
    assert channels[ls.TOPIC_SCENE_TURBINE] == "foxglove.SceneUpdate"


@pytest.mark.slow
def test_estimates_match_ground_truth_closely(run_dir: Path):
    from sitl.scoring import read_tum

    est = read_tum(run_dir / "estimate.tum")
    gt = read_tum(run_dir / "groundtruth.tum")
    assert len(est.times_usec) > 100 and len(gt.times_usec) > len(est.times_usec) / 2
    r = json.loads((run_dir / "report.json").read_text())
    assert np.isfinite(r["ape_translation_rmse_m"]["estimate"]) and r["ape_translation_rmse_m"]["estimate"] < 0.5
