"""The simulated front camera of a scenario: renders the ground-truth view at any flight time.

Shared by the offline runner (called in-process) and the live camera server (streamed to the companion
over the SITL frame protocol of :mod:`companion.io.frame_source`). The scene's look (sky, ground or sea,
sun, paint, noise) is drawn once per scenario from its seed, so both runs see the same world.

The live flight renders its frames before the clock starts (:func:`prerender`, the trajectory is known in
advance): a real camera forms its images in its own hardware, so the renderer (tens of ms a frame) must not
compete with the companion for the CPU, nor count in its frame-to-estimate latency.
"""

from __future__ import annotations

import asyncio
import logging
import multiprocessing as mp
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from companion.core.frames import Pose
from companion.io.frame_source import encode_frame_message
from companion.progress import progress
from sitl.appearance import SurfaceKind, sample_appearance
from sitl.render import render
from sitl.scenario import Scenario

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SimFrame:
    """One rendered frame: ``rgb`` (H, W, 3) uint8 at flight time ``t_usec``, ground-truth camera pose.

    ``skeleton_cam_m`` (6, 3): the TRUE turbine's skeleton points in this camera's optical frame, what an
    error-free detector sees (the oracle perception renders it; see :meth:`meta`)."""

    t_usec: int
    rgb: np.ndarray
    T_world_cam: Pose
    blank: bool
    skeleton_cam_m: np.ndarray | None = None

    def meta(self) -> dict:
        """The frame's SITL metadata: ground truth for scoring and for the oracle perception only.

        ``oracle_skeleton_cam_m`` is the true skeleton in the camera frame, independent of any world frame: with a
        survey error the companion's (surveyed) skeleton seen through the true ``T_world_cam`` is not what the
        camera sees, and an oracle that rendered it would tell the graph the camera sits at the true pose relative
        to the surveyed turbine (onshore_default realistic: 2.44 m, NEES 15)."""
        m: dict = {"T_world_cam": self.T_world_cam.as_matrix().tolist(), "blank": self.blank}
        if self.skeleton_cam_m is not None:
            m["oracle_skeleton_cam_m"] = np.asarray(self.skeleton_cam_m).tolist()
        return m


class SimCamera:
    """Renders the scenario's camera at flight time ``t_usec`` (microseconds since the flight started)."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.cam = scenario.camera.intrinsics
        self.T_body_cam = scenario.camera.mount.T_body_cam
        self.trajectory = scenario.trajectory()
        rng = np.random.default_rng(scenario.seed + 7919)
        surface = SurfaceKind.SEA if "offshore" in scenario.name else SurfaceKind.LAND
        self.appearance = sample_appearance(rng, surface)
        self._fog = np.full((self.cam.height_px, self.cam.width_px, 3), 205, np.uint8)
        self._true_skeleton_ned_m = scenario.turbine.skeleton().points_ned_m  # the rendered (true) turbine

    def skeleton_cam_m(self, T_world_cam: Pose) -> np.ndarray:
        """The true turbine's skeleton points (6, 3) in the optical frame of a camera at ``T_world_cam``."""
        return T_world_cam.inverse().apply(self._true_skeleton_ned_m)

    def frame_at(self, t_usec: int) -> SimFrame:
        T_world_cam = self.trajectory.pose_at(t_usec) @ self.T_body_cam
        if self.scenario.camera_blank_at(t_usec):
            noise = np.random.default_rng(t_usec).integers(-3, 4, self._fog.shape, dtype=np.int16)
            fog = np.clip(self._fog + noise, 0, 255).astype(np.uint8)
            return SimFrame(t_usec, fog, T_world_cam, True, self.skeleton_cam_m(T_world_cam))
        img = render(self.scenario.turbine, self.cam, T_world_cam, self.appearance, jpeg=False).image_rgb
        return SimFrame(t_usec, img, T_world_cam, False, self.skeleton_cam_m(T_world_cam))


def encode_jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


@dataclass(frozen=True)
class RenderedFrame:
    """One frame ready to stream: the JPEG, its frame metadata (ground truth for scoring) and the render cost."""

    t_usec: int
    jpeg: bytes
    meta: dict
    render_ms: float


def render_frame(camera: SimCamera, t_usec: int) -> RenderedFrame:
    """Render and JPEG-encode the frame at flight time ``t_usec``."""
    t_render = time.perf_counter()
    f = camera.frame_at(t_usec)
    jpeg = encode_jpeg(f.rgb)
    meta = {**f.meta(), "flight_usec": t_usec}
    return RenderedFrame(t_usec, jpeg, meta, (time.perf_counter() - t_render) * 1e3)


_WORKER_CAMERA: SimCamera | None = None


def _prerender_init(scenario: Scenario) -> None:
    global _WORKER_CAMERA
    _WORKER_CAMERA = SimCamera(scenario)


def _prerender_one(t_usec: int) -> RenderedFrame:
    assert _WORKER_CAMERA is not None
    return render_frame(_WORKER_CAMERA, t_usec)


def frame_times_usec(fps: float, duration_usec: int) -> list[int]:
    """Exposure times of the camera's frames ``k / fps`` over ``[0, duration_usec]``."""
    period = 1_000_000 / fps
    return [int(k * period) for k in range(int(duration_usec // period) + 1)]


def prerender(
    scenario: Scenario, duration_usec: int, workers: int = 2, show_progress: bool = True, reuse: bool = False
) -> list[RenderedFrame]:
    """Every frame of the first ``duration_usec`` of the flight, rendered by ``workers`` processes.

    ``show_progress``: a bar of the frames rendered when stderr is a terminal (never into a log or a pipe).
    ``reuse``: take the frames this process last rendered with ``reuse`` for an equal scenario and render only those
    past them (see ``_RENDERED``), in this process when they are few."""
    times = frame_times_usec(scenario.camera.fps, duration_usec)
    have = _RENDERED[1] if reuse and _RENDERED is not None and _RENDERED[0] == scenario else []
    todo = times[len(have):]
    desc = "camera pre-render"
    if workers <= 1 or (reuse and len(todo) <= _IN_PROCESS_MAX_FRAMES):  # a few: cheaper than starting processes
        camera = SimCamera(scenario)
        new = [render_frame(camera, t) for t in progress(todo, len(todo), desc, show_progress)]
    else:
        ctx = mp.get_context("spawn")  # no fork of a process with an event loop and threads
        with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_prerender_init, initargs=(scenario,)) as pool:
            new = list(progress(pool.map(_prerender_one, todo, chunksize=16), len(todo), desc, show_progress))
    frames = have + new
    if reuse:
        _remember(scenario, frames)
    return frames[:len(times)]


#: the frames last pre-rendered in this process and their scenario: a later flight of an equal scenario (its fields)
#: takes them and renders only the frames past them (the test suite flies tests/fixtures/scenario_ci.toml live six
#: times; frames depend on the scenario and the time alone). One scenario is kept (~15-55 kB a frame).
_RENDERED: tuple[Scenario, list[RenderedFrame]] | None = None
#: with ``reuse``, up to this many frames to render are rendered in this process (starting workers takes seconds)
_IN_PROCESS_MAX_FRAMES = 24


def _remember(scenario: Scenario, frames: list[RenderedFrame]) -> None:
    global _RENDERED
    if _RENDERED is None or _RENDERED[0] != scenario or len(frames) > len(_RENDERED[1]):
        _RENDERED = (scenario, frames)


class CameraServer:
    """Streams the simulated camera at its frame rate to one TCP client (the companion's SITL frame source).

    A thread releases frame ``k`` once the flight time ``flight_usec()`` (microseconds since the flight's
    start, real time) reaches its exposure time ``k / fps``, stamped with the host monotonic time of the
    exposure, ``t0_monotonic_usec + t_usec``. The frames come from ``frames`` (:func:`prerender`, for the same
    frame rate) or, past its end or without it, are rendered then, which delays them by the render time. When
    the thread falls behind, frames are skipped (the camera runs at its rate, not slower).
    """

    def __init__(
        self,
        camera: SimCamera,
        host: str,
        port: int,
        t0_monotonic_usec: int,
        flight_usec: Callable[[], int],
        frames: Sequence[RenderedFrame] = (),
    ) -> None:
        self.camera, self.host, self.port = camera, host, port
        self.frames: Sequence[RenderedFrame] = frames
        self.t0 = t0_monotonic_usec
        self.flight_usec = flight_usec
        self.fps = camera.scenario.camera.fps
        self.sent = 0
        self.skipped = 0
        self.render_ms: list[float] = []
        #: ``(flight_usec, jpeg) -> jpeg | None``: camera faults (sitl.faults); None drops the frame
        self.frame_filter: Callable[[int, bytes], bytes | None] | None = None
        self._server: asyncio.AbstractServer | None = None
        self._latest: bytes | None = None
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._render_loop, name="sim-camera", daemon=True)

    def _render_loop(self) -> None:
        period = 1_000_000 / self.fps
        k = 0
        while not self._stop.is_set():
            t = self.flight_usec()
            if t > self.camera.trajectory.duration_usec:
                break
            due = int(k * period)
            if t < due:
                time.sleep(min(0.005, (due - t) / 1e6))
                continue
            if t - due > period:  # late: skip to the current frame slot
                skip = int((t - due) // period)
                self.skipped += skip
                k += skip
                due = int(k * period)
            if k < len(self.frames) and self.frames[k].t_usec == due:
                f = self.frames[k]
            else:
                f = render_frame(self.camera, due)
            self.render_ms.append(f.render_ms)
            jpeg = f.jpeg if self.frame_filter is None else self.frame_filter(due, f.jpeg)
            if jpeg is None:  # a dropped frame
                k += 1
                continue
            msg = encode_frame_message(
                self.t0 + due, k, jpeg, self.camera.cam.width_px, self.camera.cam.height_px, f.meta
            )
            with self._cond:
                self._latest = msg
                self._cond.notify_all()
            k += 1

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        log.info("camera client connected")
        loop = asyncio.get_running_loop()
        last = None
        try:
            while not self._stop.is_set():
                msg = await loop.run_in_executor(None, self._wait_new, last)
                if msg is None or msg is last:
                    continue
                last = msg
                writer.write(msg)
                await writer.drain()
                self.sent += 1
        except (ConnectionError, asyncio.CancelledError):
            pass
        finally:
            writer.close()

    def _wait_new(self, last: bytes | None) -> bytes | None:
        with self._cond:
            self._cond.wait_for(lambda: self._latest is not last or self._stop.is_set(), timeout=0.2)
            return self._latest

    async def start(self) -> None:
        self._server = await asyncio.start_server(self._client, self.host, self.port)
        self._thread.start()

    async def stop(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)
