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
    resolution of the oracle's heatmaps (the CNN uses its own input size).

    ``threads`` defaults to 2, the target's core count, measured against 1 (results/latency/README.md,
    ``python -m companion.tools.bench_ort``, one process, interleaved, 2 shared cores): alone, one thread is 1.40x
    slower at p50 (1.23x at p99) for 0.94x the CPU; beside a busy thread it was 0.81x / 0.92x for 0.89x the CPU;
    live (60 s flights, load 31-44: two with one thread, three with two) p50 / p99 65-90 / 389-446 ms against
    61-66 / 177-485 ms: not resolvable on a shared machine. Kept at 2 until an idle 2-core machine says otherwise.
    The other ONNX Runtime options
    (``onnx_backend.OnnxSkeletonModel``: ORT_ENABLE_ALL, sequential, no spinning): no alternative beat them
    beyond the noise floor (a second session with the same options: 0.90-1.02x): ORT_ENABLE_BASIC / _EXTENDED
    0.88-1.38x the CPU and 1.08-1.55x the wall time (and not bit-identical, 1e-6), intra-op spinning 1.04-1.53x the
    CPU and 1.50-1.57x the wall time at p50."""

    mode: PerceptionMode = PerceptionMode.CNN
    model: Path = DEFAULT_MODEL
    backend: Backend = Backend.ONNX
    threads: int = 2
    heatmap_width_px: int = 320
    heatmap_height_px: int = 240
