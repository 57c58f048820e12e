"""The ``[perception]`` config types: which perception runs, on which model and backend.

They sit here, below both ``companion.io`` (which parses them from the app config) and ``companion.app`` (which
builds the perception from them), so that the I/O layer never imports the app layer. ``companion.app.perception``
re-exports them. This module imports nothing heavy.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from pathlib import Path

from companion.perception import SHIPPED_MODEL

DEFAULT_MODEL = SHIPPED_MODEL


class PerceptionMode(Enum):
    CNN = "cnn"
    ORACLE = "oracle"


class Backend(Enum):
    TORCH = "torch"
    ONNX = "onnx"


@dataclass(frozen=True)
class PerceptionConfig:
    """``mode`` cnn (default) or oracle (SITL only); ``model`` the checkpoint (``.pt``) or ONNX file;
    ``threads`` intra-op threads for inference; ``heatmap_width_px``/``heatmap_height_px`` the
    resolution of the oracle's heatmaps (the CNN uses its own input size)."""

    mode: PerceptionMode = PerceptionMode.CNN
    model: Path = DEFAULT_MODEL
    backend: Backend = Backend.ONNX
    threads: int = 2
    heatmap_width_px: int = 320
    heatmap_height_px: int = 240
