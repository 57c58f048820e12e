"""Perception: a camera frame plus prior heatmaps -> skeleton heatmaps (7, H, W).

``CNN`` (the default) runs the shipped skeleton network. ``ORACLE`` is for the simulator only: it renders the
heatmaps an error-free detector would give of the TRUE turbine, from the ground truth the SITL frame stream attaches
to each frame: ``meta["oracle_skeleton_cam_m"]``, the true skeleton's 6 points in the camera's optical frame. It keeps
the estimator testable without a network and is never the default. A frame without that key (a test's hand-made
frame) falls back to the companion's own skeleton seen through ``meta["T_world_cam"]``, which is the true view only
when the companion's turbine is the true one (no survey error).
"""

from __future__ import annotations

import logging
from typing import Protocol

import numpy as np

from companion.core.camera import CameraIntrinsics
from companion.core.frames import Pose
from companion.core.heatmaps import LABEL_SIGMA_PX, project_skeleton, render_heatmaps
from companion.core.skeleton import Skeleton
from companion.errors import ConfigError, LinkError, ValidationError
from companion.io.frame_source import Frame
from companion.perception.config import DEFAULT_MODEL, Backend, PerceptionConfig, PerceptionMode

log = logging.getLogger(__name__)

#: the config types live in companion.perception.config (below io and app) and are re-exported here
__all__ = ["DEFAULT_MODEL", "Backend", "PerceptionConfig", "PerceptionMode"]
__all__ += ["Perception", "CnnPerception", "OraclePerception", "make_perception"]


class Perception(Protocol):
    """What the pipeline needs from perception."""

    @property
    def size_px(self) -> tuple[int, int]:
        """(width, height) of the heatmaps it returns (and of the priors it takes)."""
        ...

    def heatmaps(self, frame: Frame, prior: np.ndarray) -> np.ndarray:
        """Heatmaps (7, H, W) float32 in 0..1 for ``frame`` given ``prior`` (7, H, W)."""
        ...


class CnnPerception:
    """The skeleton CNN (torch or ONNX Runtime backend)."""

    def __init__(self, config: PerceptionConfig) -> None:
        from companion.perception.inference import Backend as NetBackend
        from companion.perception.inference import SkeletonNet

        if not config.model.is_file():
            raise ConfigError(f"perception.model: file not found: {config.model}")
        self.net = SkeletonNet(config.model, backend=NetBackend(config.backend.value), threads=config.threads)

    @property
    def size_px(self) -> tuple[int, int]:
        w, h = self.net.input_size
        return int(w), int(h)

    def heatmaps(self, frame: Frame, prior: np.ndarray) -> np.ndarray:
        return self.net.infer(frame.rgb, prior)


class OraclePerception:
    """Error-free heatmaps of the true turbine from the simulator's ground truth (``frame.meta``, see the module)."""

    def __init__(self, config: PerceptionConfig, cam: CameraIntrinsics, skeleton: Skeleton) -> None:
        self.cam = cam.scaled(config.heatmap_width_px, config.heatmap_height_px)
        self.skeleton = skeleton

    @property
    def size_px(self) -> tuple[int, int]:
        return self.cam.width_px, self.cam.height_px

    def heatmaps(self, frame: Frame, prior: np.ndarray) -> np.ndarray:
        if frame.meta.get("blank"):  # the simulator showed fog: there is nothing to see
            return np.zeros((7, self.cam.height_px, self.cam.width_px), np.float32)
        pts = frame.meta.get("oracle_skeleton_cam_m")
        if pts is not None:  # the true turbine in the camera frame: what the camera sees, whatever the survey
            try:
                sk = Skeleton(np.asarray(pts, dtype=np.float64))
            except (ValidationError, ValueError, TypeError) as e:
                raise LinkError(f"frame {frame.seq}: meta.oracle_skeleton_cam_m: {e}") from None
            return render_heatmaps(project_skeleton(self.cam, Pose.identity(), sk), LABEL_SIGMA_PX)
        M = frame.meta.get("T_world_cam")
        if M is None:
            raise LinkError(f"frame {frame.seq}: oracle perception needs the SITL ground truth (meta.T_world_cam)")
        T = Pose.from_matrix(np.asarray(M, dtype=np.float64))
        return render_heatmaps(project_skeleton(self.cam, T, self.skeleton), LABEL_SIGMA_PX)


def make_perception(config: PerceptionConfig, cam: CameraIntrinsics, skeleton: Skeleton) -> Perception:
    if config.mode is PerceptionMode.ORACLE:
        log.warning("perception mode 'oracle': heatmaps come from the simulator's ground truth (SITL only)")
        return OraclePerception(config, cam, skeleton)
    return CnnPerception(config)
