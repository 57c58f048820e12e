"""The pipeline with ``[edges] enabled``: a keyframe's line correspondences come back refined on the image."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from companion.app.perception import OraclePerception, PerceptionConfig
from companion.app.pipeline import KeyframeOutput, LocalisationPipeline
from companion.core.camera import project_points
from companion.core.edges import EdgeConfig
from companion.io.config import load_config
from companion.io.frame_source import Frame
from sitl.companion_config import write_companion_config
from sitl.scenario import load_scenario
from sitl.sim_camera import SimCamera


class _BiasedOracle(OraclePerception):
    """Error-free heatmaps moved 1.5 px right and 1 px down: a network's bias."""

    def heatmaps(self, frame: Frame, prior: np.ndarray) -> np.ndarray:
        hm = super().heatmaps(frame, prior)
        w, h = self.size_px
        m = np.float32([[1, 0, 1.5], [0, 1, 1.0]])
        return np.stack([cv2.warpAffine(c, m, (w, h)) for c in hm])


def _keyframe(tmp_path: Path, edges: EdgeConfig) -> tuple[KeyframeOutput, LocalisationPipeline, object]:
    sc = load_scenario("onshore_default")
    cfg = load_config(
        write_companion_config(
            tmp_path / "c.toml", sc, mavlink_url="udpin://127.0.0.1:14540", camera_url="tcp://127.0.0.1:5600"
        )
    )
    sk = cfg.turbine.skeleton(cfg.search.s_tower, cfg.search.s_hub, cfg.search.s_blade)
    perception = _BiasedOracle(PerceptionConfig(), cfg.camera, sk)
    pipe = LocalisationPipeline(
        cfg.turbine, cfg.camera, cfg.mount, perception, cfg.search, cfg.graph, cfg.keyframes, edges=edges
    )
    simcam = SimCamera(sc)
    t = 1_000_000
    f = simcam.frame_at(t)
    frame = Frame(t, 0, f.rgb, None, {"T_world_cam": f.T_world_cam.as_matrix().tolist()})
    out = pipe.process(frame, simcam.trajectory.pose_at(t))
    assert isinstance(out, KeyframeOutput)
    return out, pipe, f.T_world_cam


def _tower_residuals_px(out: KeyframeOutput, pipe: LocalisationPipeline, T_world_cam) -> np.ndarray:  # type: ignore[no-untyped-def]
    c = out.correspondences
    tower = np.asarray(c.line_index) == 0
    assert tower.sum() >= 10
    truth = project_points(pipe.cam_hm, T_world_cam.inverse(), c.line_world_ned_m[tower]).uv_px
    return np.sum((c.line_uv_px[tower] - truth) * c.line_normal_px[tower], axis=1)


def test_edge_refinement_takes_the_network_bias_out_of_the_tower_samples(tmp_path: Path):
    off, pipe_off, T = _keyframe(tmp_path, EdgeConfig(enabled=False))
    on, pipe_on, _ = _keyframe(tmp_path, EdgeConfig(enabled=True))
    r_off, r_on = _tower_residuals_px(off, pipe_off, T), _tower_residuals_px(on, pipe_on, T)
    assert np.sqrt(np.mean(r_off**2)) > 1.2  # the bias, as the network left it
    # Where the blade pointing down hangs in front of the tower the samples are ambiguous and stay; the
    # lower tower, alone against the ground, is refined.
    moved = np.abs(r_on - r_off) > 0.1
    assert moved.mean() > 0.3
    assert np.sqrt(np.mean(r_on[moved] ** 2)) < 0.6


def test_samples_near_another_body_are_flagged_ambiguous_for_the_graph(tmp_path: Path):
    """The blade pointing down hangs in front of the tower: those tower and blade samples are flagged (the
    graph weighs them with ``ambiguous_line_sigma_px``) and keep the network's position; the nacelle, which meets
    every blade at the hub, is never flagged (its body sigma covers it)."""
    on, _, _ = _keyframe(tmp_path, EdgeConfig(enabled=True))
    c = on.correspondences
    assert c.line_ambiguous is not None and len(c.line_ambiguous) == c.n_lines
    li = np.asarray(c.line_index)
    amb = np.asarray(c.line_ambiguous)
    assert amb[li == 0].any() and not amb[li == 0].all()
    assert not amb[li == 1].any()
    off, _, _ = _keyframe(tmp_path, EdgeConfig(enabled=False))
    assert off.correspondences.line_ambiguous is None
