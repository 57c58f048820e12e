"""LocalisationPipeline.reinitialise: a new graph from the GPS/IMU pose, or seeded with a carried correction."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from companion.app.perception import OraclePerception, PerceptionConfig
from companion.app.pipeline import KeyframeOutput, LocalisationPipeline
from companion.core.frames import Pose, so3_exp
from companion.core.graph import GraphSeed
from companion.io.config import load_config
from companion.io.frame_source import Frame
from sitl.companion_config import write_companion_config
from sitl.scenario import load_scenario
from sitl.sim_camera import SimCamera

#: the GPS/IMU error the previous graph had learnt: 1.2 m east, 0.6 m up, 1 deg of heading
CORRECTION = Pose(so3_exp([0.0, 0.0, np.radians(1.0)]), [0.0, 1.2, -0.6])


def _pipeline(tmp_path: Path) -> tuple[LocalisationPipeline, SimCamera]:
    sc = load_scenario("onshore_default")
    cfg = load_config(
        write_companion_config(
            tmp_path / "c.toml", sc, mavlink_url="udpin://127.0.0.1:14540", camera_url="tcp://127.0.0.1:5600"
        )
    )
    sk = cfg.turbine.skeleton(cfg.search.s_tower, cfg.search.s_hub, cfg.search.s_blade)
    return LocalisationPipeline.from_config(cfg, OraclePerception(PerceptionConfig(), cfg.camera, sk)), SimCamera(sc)


def test_seeded_reinitialisation_predicts_and_starts_from_the_carried_correction(tmp_path: Path):
    pipe, simcam = _pipeline(tmp_path)
    t = 2_000_000
    T_true = simcam.trajectory.pose_at(t)
    T_tel = Pose(CORRECTION.R.T @ T_true.R, T_true.t - CORRECTION.t)  # telemetry off by exactly the correction
    pipe.reinitialise()
    assert pipe.predict(T_tel).is_close(T_tel, 1e-12, 1e-12)  # bare: the GPS/IMU pose
    pipe.reinitialise(GraphSeed(CORRECTION, 0.3, np.radians(0.3)))
    assert pipe.predict(T_tel).is_close(T_true, 1e-9, 1e-9)
    f = simcam.frame_at(t)
    out = pipe.process(Frame(t, 0, f.rgb, None, {"T_world_cam": f.T_world_cam.as_matrix().tolist()}), T_tel)
    assert isinstance(out, KeyframeOutput) and out.reinitialised
    assert out.T_world_body_predicted.is_close(T_true, 1e-9, 1e-9)
    d_pos, d_rot = out.T_world_body.distance_to(T_true)
    assert d_pos < 0.15 and np.degrees(d_rot) < 0.2, (d_pos, np.degrees(d_rot))
    # the next keyframe is predicted from this one, as usual
    assert pipe.predict(T_tel).is_close(out.T_world_body, 1e-9, 1e-9)
