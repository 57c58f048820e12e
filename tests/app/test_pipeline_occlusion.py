"""The pipeline drops the line samples where one body covers another (``[search] occlusion``)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from companion.app.perception import OraclePerception, PerceptionConfig
from companion.app.pipeline import KeyframeOutput, LocalisationPipeline
from companion.core.search import Occlusion
from companion.io.config import load_config
from companion.io.frame_source import Frame
from sitl.companion_config import write_companion_config
from sitl.scenario import load_scenario
from sitl.sim_camera import SimCamera

#: On the default inspection's tower climb the blade parked pointing down hangs between camera and tower.
T_USEC = 40_000_000


def _samples(tmp_path: Path, occlusion: Occlusion, line: int) -> tuple[np.ndarray, LocalisationPipeline]:
    sc = load_scenario("onshore_default")
    cfg = load_config(
        write_companion_config(
            tmp_path / "c.toml", sc, mavlink_url="udpin://127.0.0.1:14540", camera_url="tcp://127.0.0.1:5600"
        )
    )
    search = replace(cfg.search, occlusion=occlusion)
    sk = cfg.turbine.skeleton(search.s_tower, search.s_hub, search.s_blade)
    pipe = LocalisationPipeline(
        cfg.turbine,
        cfg.camera,
        cfg.mount,
        OraclePerception(PerceptionConfig(), cfg.camera, sk),
        search,
        cfg.graph,
        cfg.keyframes,
    )
    simcam = SimCamera(sc)
    f = simcam.frame_at(T_USEC)
    meta = {"T_world_cam": f.T_world_cam.as_matrix().tolist()}
    out = pipe.process(Frame(T_USEC, 0, f.rgb, None, meta), simcam.trajectory.pose_at(T_USEC))
    assert isinstance(out, KeyframeOutput)
    c = out.correspondences
    assert (out.n_lines_occluded > 0) is (occlusion is not Occlusion.KEEP)  # counted for the log
    return np.asarray(c.line_world_ned_m)[np.asarray(c.line_index) == line], pipe


def _dropped(kept: np.ndarray, everything: np.ndarray) -> np.ndarray:
    return np.array([x for x in everything if not np.any(np.all(np.isclose(kept, x), axis=1))]).reshape(-1, 3)


def test_tower_samples_behind_the_blade_are_not_matched(tmp_path: Path):
    kept, pipe = _samples(tmp_path, Occlusion.HIDDEN, 0)
    everything, _ = _samples(tmp_path, Occlusion.KEEP, 0)
    pts = pipe.skeleton.points_ned_m
    tip_down_z = pts[3:, 2].max()  # the lowest blade tip (NED: down is +z)
    assert pts[1, 2] < tip_down_z < pts[0, 2]  # it hangs beside the tower, above the ground
    dropped = _dropped(kept, everything)
    assert len(dropped) >= 5 and len(kept) < len(everything)
    # what is dropped is tower the blade covers: within the blade's height, down to a little below its tip
    assert np.all((dropped[:, 2] < tip_down_z + 8.0) & (dropped[:, 2] > pts[1, 2]))
    # the blade in front is kept with "hidden", dropped too with "both"
    blade_hidden, _ = _samples(tmp_path, Occlusion.HIDDEN, 3)
    blade_all, _ = _samples(tmp_path, Occlusion.KEEP, 3)
    blade_both, _ = _samples(tmp_path, Occlusion.BOTH, 3)
    assert len(blade_all) >= 5 and len(blade_hidden) == len(blade_all)
    assert len(blade_both) < len(blade_all)
    tower_both, _ = _samples(tmp_path, Occlusion.BOTH, 0)
    assert len(tower_both) <= len(kept)
