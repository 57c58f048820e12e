"""Camera frames in: one interface over OpenCV capture (V4L2, GStreamer, RTSP/HTTP), video files and the SITL stream.

Every :class:`Frame` carries ``time_usec``, its capture time on the host's monotonic clock
(``time.monotonic_ns() // 1000``), the clock the telemetry buffer uses too. Frames are never queued
without bound: each source keeps only the newest frame in a :class:`LatestFrame` slot and the pipeline
takes it when it is ready (older frames are counted as dropped).

The SITL stream (``tcp://HOST:PORT``) is a small length-prefixed protocol ("turbine-loc frame stream v1"):
each message is a 4-byte big-endian header length, a UTF-8 JSON header
``{"v": 1, "time_usec": int, "seq": int, "width": int, "height": int, "encoding": "jpeg", "size": int,
"meta": {...}}`` and ``size`` bytes of JPEG. ``meta`` may carry simulator-only data (the ground-truth
camera pose ``T_world_cam`` as a 4x4 list) that only the SITL "oracle" perception mode reads.
"""

from __future__ import annotations

import asyncio
import json
import logging
import re
import struct
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import cv2
import numpy as np

from companion.errors import ConfigError, LinkError
from companion.io.clock import monotonic_usec

log = logging.getLogger(__name__)

HEADER_LEN = struct.Struct(">I")
MAX_HEADER_BYTES = 64 * 1024
MAX_FRAME_BYTES = 32 * 1024 * 1024


@dataclass(frozen=True)
class Frame:
    """One camera frame: ``rgb`` (H, W, 3) uint8, capture ``time_usec`` (monotonic), sequence number."""

    time_usec: int
    seq: int
    rgb: np.ndarray
    jpeg: bytes | None = None
    meta: Mapping[str, Any] = field(default_factory=dict)


class SourceKind(Enum):
    SITL = "sitl"  # tcp://host:port, the SITL camera stream
    V4L2 = "v4l2"  # /dev/videoN or an index
    GSTREAMER = "gstreamer"  # a GStreamer pipeline ending in appsink
    URL = "url"  # rtsp://, http(s):// stream that OpenCV/FFmpeg opens
    FILE = "file"  # a video file, played at its own frame rate


class LatestFrame:
    """A one-frame slot: writers replace, the reader takes the newest. Thread- and asyncio-safe."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._frame: Frame | None = None
        self._event = threading.Event()
        self.received = 0
        self.dropped = 0

    def put(self, frame: Frame) -> None:
        with self._lock:
            if self._frame is not None:
                self.dropped += 1
            self._frame = frame
            self.received += 1
            self._event.set()

    def take(self) -> Frame | None:
        with self._lock:
            f, self._frame = self._frame, None
            self._event.clear()
            return f

    async def wait(self, timeout_s: float) -> Frame | None:
        """The newest frame, waiting up to ``timeout_s`` for one to arrive."""
        deadline = time.monotonic() + timeout_s
        while True:
            f = self.take()
            if f is not None:
                return f
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            await asyncio.sleep(min(0.005, remaining))


def decode_jpeg(data: bytes, what: str) -> np.ndarray:
    """RGB uint8 (H, W, 3) of JPEG bytes; LinkError naming ``what`` if undecodable."""
    try:  # OpenCV asserts on an empty buffer (a frame of size 0) instead of returning None
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    except cv2.error:
        img = None
    if img is None:
        raise LinkError(f"{what}: frame is not a decodable JPEG")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def encode_frame_message(time_usec: int, seq: int, jpeg: bytes, width: int, height: int, meta: dict) -> bytes:
    """One message of the SITL frame stream protocol (see module docstring)."""
    header = json.dumps(
        {
            "v": 1,
            "time_usec": int(time_usec),
            "seq": int(seq),
            "width": width,
            "height": height,
            "encoding": "jpeg",
            "size": len(jpeg),
            "meta": meta,
        }
    ).encode()
    return HEADER_LEN.pack(len(header)) + header + jpeg


def parse_header(raw: bytes, what: str) -> dict[str, Any]:
    try:
        h = json.loads(raw.decode())
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise LinkError(f"{what}: frame header is not JSON") from None
    if not isinstance(h, dict) or h.get("v") != 1:
        raise LinkError(f"{what}: unsupported frame header version {h.get('v') if isinstance(h, dict) else h!r}")
    for k in ("time_usec", "seq", "size"):
        if not isinstance(h.get(k), int) or h[k] < 0:
            raise LinkError(f"{what}: frame header field {k!r} missing or invalid")
    if h.get("encoding") != "jpeg":
        raise LinkError(f"{what}: frame header field 'encoding' must be 'jpeg', got {h.get('encoding')!r}")
    if h["size"] > MAX_FRAME_BYTES:
        raise LinkError(f"{what}: frame of {h['size']} bytes exceeds {MAX_FRAME_BYTES}")
    return h


class TcpFrameSource:
    """Client of the SITL camera stream. ``run()`` reads until cancelled; frames go to ``slot``.

    A malformed message is logged (one line) and the connection re-opened; the flight loop never sees it.
    """

    def __init__(self, url: str, slot: LatestFrame, reconnect_s: float = 0.5) -> None:
        if not url.startswith("tcp://") or ":" not in url[6:]:
            raise ConfigError(f"camera.device: SITL stream must be tcp://HOST:PORT, got {url!r}")
        host, port = url[6:].rsplit(":", 1)
        self.host, self.port = host, int(port)
        self.url = url
        self.slot = slot
        self.reconnect_s = reconnect_s
        self.errors = 0

    async def run(self) -> None:
        while True:
            try:
                reader, writer = await asyncio.open_connection(self.host, self.port)
            except OSError:
                await asyncio.sleep(self.reconnect_s)
                continue
            log.info("connected to frame stream %s", self.url)
            try:
                while True:
                    n = HEADER_LEN.unpack(await reader.readexactly(HEADER_LEN.size))[0]
                    if n > MAX_HEADER_BYTES:
                        raise LinkError(f"{self.url}: frame header of {n} bytes is too large")
                    h = parse_header(await reader.readexactly(n), self.url)
                    jpeg = await reader.readexactly(h["size"])
                    rgb = decode_jpeg(jpeg, f"{self.url} frame {h['seq']}")
                    self.slot.put(Frame(h["time_usec"], h["seq"], rgb, jpeg, h.get("meta") or {}))
            except asyncio.IncompleteReadError:
                log.info("frame stream %s closed", self.url)
            except (LinkError, ConnectionError) as exc:
                self.errors += 1
                log.warning("frame stream %s: %s; reconnecting", self.url, exc)
            finally:
                writer.close()
            await asyncio.sleep(self.reconnect_s)


class OpenCvFrameSource:
    """OpenCV ``VideoCapture`` in a reader thread: V4L2 device, GStreamer pipeline, RTSP/HTTP URL or a file.

    Capture time: arrival on the monotonic clock minus ``latency_usec`` (the camera/driver delay, from config).
    For files, frames are paced at the file's frame rate and stamped from the start time plus
    ``CAP_PROP_POS_MSEC``.
    """

    def __init__(
        self,
        kind: SourceKind,
        device: str,
        slot: LatestFrame,
        latency_usec: int = 0,
        size_px: tuple[int, int] | None = None,
    ) -> None:
        self.kind, self.device, self.slot, self.latency_usec = kind, device, slot, latency_usec
        self.size_px = size_px
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.cap = self._open()

    def _open(self) -> cv2.VideoCapture:
        if self.kind is SourceKind.V4L2:
            dev: str | int = int(self.device) if self.device.isdigit() else self.device
            cap = cv2.VideoCapture(dev, cv2.CAP_V4L2)
        elif self.kind is SourceKind.GSTREAMER:
            cap = cv2.VideoCapture(self.device, cv2.CAP_GSTREAMER)
        else:
            cap = cv2.VideoCapture(self.device)
        if not cap.isOpened():
            hint = ""
            if self.kind is SourceKind.GSTREAMER and re.search(r"GStreamer:\s+NO", cv2.getBuildInformation()):
                hint = " (this OpenCV build has no GStreamer support; use a V4L2 device or an OpenCV built with it)"
            raise ConfigError(f"camera.device: cannot open {self.kind.value} source {self.device!r}{hint}")
        if self.size_px is not None and self.kind is not SourceKind.FILE:
            # Ask for the calibrated size; drivers often open at 640x480 otherwise (the pipeline refuses
            # frames whose size differs from the calibration).
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.size_px[0])
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.size_px[1])
        return cap

    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name=f"frames-{self.kind.value}", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.cap.release()

    def _loop(self) -> None:
        t0 = monotonic_usec()
        fps = self.cap.get(cv2.CAP_PROP_FPS) or 30.0
        seq = 0
        while not self._stop.is_set():
            ok, bgr = self.cap.read()
            if not ok:
                if self.kind is SourceKind.FILE:
                    log.info("video file %s ended", self.device)
                    return
                time.sleep(0.01)
                continue
            if self.kind is SourceKind.FILE:
                t = t0 + int(self.cap.get(cv2.CAP_PROP_POS_MSEC) * 1000)
                delay = (t - monotonic_usec()) / 1e6
                if delay > 0:
                    time.sleep(min(delay, 2.0 / fps))
            else:
                t = monotonic_usec() - self.latency_usec
            self.slot.put(Frame(t, seq, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)))
            seq += 1


def parse_source_kind(value: str) -> SourceKind:
    try:
        return SourceKind(value)
    except ValueError:
        raise ConfigError(
            f"camera.source: must be one of {', '.join(k.value for k in SourceKind)}, got {value!r}"
        ) from None
