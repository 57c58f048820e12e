"""Settings and counters of the session recorder (:mod:`companion.io.mcap_log`): the ``[log]`` keys of the app's
config (:class:`RecorderConfig`) and what a recording did (:class:`RecorderStats`)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from companion.errors import ValidationError
from companion.io import log_schema as ls
from companion.io.mcap_encode import Compression, ImageFormat


@dataclass(frozen=True)
class RecorderConfig:
    """Recorder settings (defaults are the flight defaults).

    chunk_size_bytes: a chunk is finished when its uncompressed size passes this.
    flush_interval_s: ... or when it holds this much data (log time or wall time): the crash-loss bound.
    fsync: fsync the file after each finished chunk (survives power loss, not only process death).
    queue_max_messages / queue_max_bytes: queue bounds; beyond them new messages are dropped.
    image_format / jpeg_quality: encoding of raw camera frames (JPEG input is passed through).
    image_scale: camera frames (``log_image``) are resized by this factor (0 < s <= 1); annotations
        follow so they stay aligned in Foxglove. Heatmaps are logged at their own resolution.
    image_decimation / heatmap_decimation: log every n-th call per topic (1 = all).
    image_max_rate_hz / heatmap_max_rate_hz: log camera images / heatmaps at most this often per topic, by
        their own time (0 = every one). Images are most of a session: measured on 30 s of the default scenario
        offline, 35.7 MB per minute at the defaults (camera images 85 %, 640x480 JPEG q85 at 15 fps, heatmaps
        and prior 4 %); with ``image_max_rate_hz = 2`` and ``heatmap_max_rate_hz = 1`` (for long real flights)
        6.9 MB per minute, every pose, estimate, keyframe record, transform, health event and log line kept.
        Replay (``companion replay``) needs every frame: leave them at 0 to replay a session.
    heatmap_format: encoding of the colourised heatmap images.
    display_frame: parent frame of ``ned`` on /tf (``enu``: z up for Foxglove), published with the first message
        and with every camera frame (:func:`companion.app.session_log.log_frame`); None = off.
    """

    chunk_size_bytes: int = 512 * 1024
    flush_interval_s: float = 0.5
    compression: Compression = Compression.ZSTD
    fsync: bool = True
    queue_max_messages: int = 2000
    queue_max_bytes: int = 64 * 1024 * 1024
    image_format: ImageFormat = ImageFormat.JPEG
    jpeg_quality: int = 85
    image_scale: float = 1.0
    image_decimation: int = 1
    heatmap_decimation: int = 1
    image_max_rate_hz: float = 0.0
    heatmap_max_rate_hz: float = 0.0
    heatmap_format: ImageFormat = ImageFormat.JPEG
    display_frame: str | None = ls.FRAME_ENU

    def __post_init__(self) -> None:
        if self.chunk_size_bytes < 1024:
            raise ValidationError(f"chunk_size_bytes must be >= 1024, got {self.chunk_size_bytes}")
        if not (0.0 < self.flush_interval_s <= 60.0):
            raise ValidationError(f"flush_interval_s must be in (0, 60], got {self.flush_interval_s}")
        if self.queue_max_messages < 1 or self.queue_max_bytes < 1024:
            raise ValidationError("queue_max_messages must be >= 1 and queue_max_bytes >= 1024")
        if not (1 <= self.jpeg_quality <= 100):
            raise ValidationError(f"jpeg_quality must be in 1..100, got {self.jpeg_quality}")
        if not (0.0 < self.image_scale <= 1.0):
            raise ValidationError(f"image_scale must be in (0, 1], got {self.image_scale}")
        if self.image_decimation < 1 or self.heatmap_decimation < 1:
            raise ValidationError("image_decimation and heatmap_decimation must be >= 1")
        for name in ("image_max_rate_hz", "heatmap_max_rate_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 1000.0):
                raise ValidationError(f"{name} must be in [0, 1000] (0: no limit), got {v}")
        object.__setattr__(self, "compression", Compression(self.compression))
        object.__setattr__(self, "image_format", ImageFormat(self.image_format))
        object.__setattr__(self, "heatmap_format", ImageFormat(self.heatmap_format))


@dataclass(frozen=True)
class RecorderStats:
    """Counts per topic: ``written`` (in a chunk handed to the file), ``dropped`` (queue full, encode
    failure, disk error, or logged after close), ``decimated`` (skipped on purpose by config).
    Messages in the chunk in progress are in neither ``written`` nor ``dropped`` yet."""

    written: Mapping[str, int]
    dropped: Mapping[str, int]
    decimated: Mapping[str, int]
    bytes_written: int
    chunks_flushed: int
    queue_depth: int
    error: str | None = None

    @property
    def total_written(self) -> int:
        return sum(self.written.values())

    @property
    def total_dropped(self) -> int:
        return sum(self.dropped.values())
