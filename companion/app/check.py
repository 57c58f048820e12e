"""``companion check``: the pilot's pre-flight check, one readiness line per item (ok / warn / fail).

:func:`run_check` goes through what ``companion run`` needs, in order, and never sends anything to the autopilot
but requests (message rates, GPS_GLOBAL_ORIGIN, parameter reads):

1. **config**: the config file, the turbine and the camera calibration load and validate;
2. **camera**: the configured source opens at the calibration's capture size (OpenCV sources are asked for it),
   frames arrive, their size is the calibration's and their rate is measured;
3. **model**: the perception model loads and one inference is timed;
4. **autopilot**: a PX4/ArduPilot heartbeat binds the link; the EKF origin (GPS_GLOBAL_ORIGIN, without which the
   app never sends) is reported and compared with a ``[home]``; the telemetry streams' rates are measured against
   ``[connection.rates]``; the autopilot answers TIMESYNC; its external-vision parameters are read and judged
   (:mod:`companion.app.check_params`).

A fail on any line makes :attr:`CheckReport.ready` False (``companion check`` then exits 1).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.app.check_params import ARDUPILOT_PARAMS, PX4_PARAMS, CheckItem, Level, ardupilot_items, px4_items
from companion.core.origin import EkfOrigin, origin_distance_m
from companion.errors import TurbineLocError
from companion.io.config import AppConfig, load_config
from companion.io.frame_source import Frame, LatestFrame, OpenCvFrameSource, SourceKind, TcpFrameSource
from companion.io.tomlfile import read_toml

log = logging.getLogger(__name__)

__all__ = ["CheckItem", "CheckOptions", "CheckReport", "Level", "run_check"]

#: below this camera rate (Hz) the keyframe policy is starved (keyframes are taken at a few Hz)
MIN_CAMERA_HZ = 5.0
#: a telemetry stream below this fraction of its requested rate is a warning; attitude or position below
#: ``RATE_FAIL_FRACTION`` (or absent) a fail: the app's pose is interpolated from them
RATE_WARN_FRACTION = 0.8
RATE_FAIL_FRACTION = 0.5


@dataclass(frozen=True)
class CheckOptions:
    """How long to look: ``frames`` camera frames (at most ``camera_timeout_s``), ``listen_s`` of telemetry, and
    which parts to run."""

    frames: int = 30
    camera_timeout_s: float = 5.0
    listen_s: float = 3.0
    connect_timeout_s: float | None = None  # None: [connection] connect_timeout_s
    camera: bool = True
    model: bool = True
    autopilot: bool = True


@dataclass(frozen=True)
class CheckReport:
    source: Path
    items: tuple[CheckItem, ...]

    @property
    def ready(self) -> bool:
        return not any(i.level is Level.FAIL for i in self.items)

    def count(self, level: Level) -> int:
        return sum(i.level is level for i in self.items)

    def table(self) -> str:
        width = max([len(i.name) for i in self.items] + [8])
        lines = [f"companion check: {self.source}"]
        lines += [f"  {i.level.value.upper() if i.level is Level.FAIL else i.level.value:<5} {i.name:<{width}}  "
                  f"{i.detail}" for i in self.items]
        n_fail, n_warn = self.count(Level.FAIL), self.count(Level.WARN)
        verdict = "READY" if self.ready else "NOT READY"
        lines.append(f"{verdict}: {n_fail} fail, {n_warn} warn, {self.count(Level.OK)} ok")
        return "\n".join(lines)


def run_check(path: str | Path, options: CheckOptions | None = None) -> CheckReport:
    """The whole pre-flight check (see the module docstring)."""
    return asyncio.run(check_async(Path(path), options or CheckOptions()))


async def check_async(path: Path, options: CheckOptions) -> CheckReport:
    items: list[CheckItem] = []
    try:
        config = load_config(path, origin_from_autopilot=True)
    except TurbineLocError as exc:
        items.append(CheckItem("config", Level.FAIL, str(exc)))
        return CheckReport(path, tuple(items))
    items.append(CheckItem("config", Level.OK, f"{path} loads"))
    items += _turbine_items(config)
    items.append(_calibration_item(path, config))
    if options.camera:
        items += await _camera_items(config, options)
    if options.model:
        items.append(await asyncio.get_running_loop().run_in_executor(None, _model_item, config))
    if options.autopilot:
        items += await _autopilot_items(config, options)
    return CheckReport(path, tuple(items))


# ---- config --------------------------------------------------------------------------------------------------
def _turbine_items(config: AppConfig) -> list[CheckItem]:
    t, site = config.turbine, config.site
    what = f"{t.name}: tower {t.tower_height_m:g} m, blades {t.blade_length_m:g} m"
    if site is not None and site.base_geodetic is not None:
        g = site.base_geodetic
        return [CheckItem("turbine", Level.OK, f"{what}, base {g.lat_deg:.7f} {g.lon_deg:.7f} {g.alt_m:.1f} m "
                                               "(placed about the autopilot's EKF origin)")]
    b = t.base_ned_m
    if site is not None and site.reference is None:
        return [CheckItem("turbine", Level.WARN, f"{what}, base_ned_m {b[0]:.1f} {b[1]:.1f} {b[2]:.1f} m about "
                                                 "whatever EKF origin the autopilot has: right only if it is where "
                                                 "it was when measured (give base_geodetic)")]
    return [CheckItem("turbine", Level.OK, f"{what}, base_ned_m {b[0]:.1f} {b[1]:.1f} {b[2]:.1f} m about [home]")]


def _calibration_item(path: Path, config: AppConfig) -> CheckItem:
    cam = config.camera
    raw = read_toml(path).get("camera", {})
    what = f"{cam.width_px}x{cam.height_px}, fx {cam.fx_px:.1f} fy {cam.fy_px:.1f} px"
    if isinstance(raw, dict) and "calibration_file" in raw:
        return CheckItem("calibration", Level.OK, f"{what} from {raw['calibration_file']}")
    if isinstance(raw, dict) and "hfov_deg" in raw:
        return CheckItem("calibration", Level.WARN, f"{what} from hfov_deg: nominal, not a calibration "
                                                    "(companion calibrate)")
    return CheckItem("calibration", Level.OK, f"{what} (in the config)")


# ---- camera --------------------------------------------------------------------------------------------------
async def _camera_items(config: AppConfig, options: CheckOptions) -> list[CheckItem]:
    st, cam = config.stream, config.camera
    want = (cam.width_px, cam.height_px)
    slot = LatestFrame()
    frames: list[Frame] = []
    opencv: OpenCvFrameSource | None = None
    task: asyncio.Task[None] | None = None
    opened = ""
    try:
        if st.source is SourceKind.SITL:
            task = asyncio.ensure_future(TcpFrameSource(st.device, slot).run())
        else:
            opencv = OpenCvFrameSource(st.source, st.device, slot, st.latency_usec, want)  # asks for the size
            import cv2

            opened = (f", opened at {int(opencv.cap.get(cv2.CAP_PROP_FRAME_WIDTH))}x"
                      f"{int(opencv.cap.get(cv2.CAP_PROP_FRAME_HEIGHT))}")
            opencv.start()
        deadline = time.monotonic() + options.camera_timeout_s
        arrivals: list[float] = []
        while len(frames) < options.frames and time.monotonic() < deadline:
            f = await slot.wait(min(0.5, max(0.01, deadline - time.monotonic())))
            if f is not None:
                frames.append(f)
                arrivals.append(time.monotonic())
    except TurbineLocError as exc:
        return [CheckItem("camera", Level.FAIL, str(exc))]
    finally:
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        if opencv is not None:
            opencv.stop()
    if not frames:
        return [CheckItem("camera", Level.FAIL, f"no frame from {st.source.value} {st.device} within "
                                                f"{options.camera_timeout_s:g} s{opened}")]
    h, w = frames[-1].rgb.shape[:2]
    rate = (len(arrivals) - 1) / (arrivals[-1] - arrivals[0]) if len(arrivals) > 1 and arrivals[-1] > arrivals[0] \
        else math.nan
    what = f"{len(frames)} frames {w}x{h} at {rate:.1f} Hz from {st.source.value} {st.device}{opened}"
    items: list[CheckItem] = []
    if (w, h) != want:
        items.append(CheckItem("camera size", Level.FAIL, f"frames are {w}x{h}, the calibration is {want[0]}x{want[1]}"
                                                          ": set the capture size or calibrate at this size"))
    else:
        items.append(CheckItem("camera size", Level.OK, f"{w}x{h}, as calibrated"))
    level = Level.OK if math.isfinite(rate) and rate >= MIN_CAMERA_HZ else Level.WARN
    items.append(CheckItem("camera", level, what + ("" if level is Level.OK else f" (below {MIN_CAMERA_HZ:g} Hz)")))
    return items


# ---- model ---------------------------------------------------------------------------------------------------
def _model_item(config: AppConfig) -> CheckItem:
    from companion.app.perception import CnnPerception, PerceptionMode

    pc = config.perception
    if pc.mode is PerceptionMode.ORACLE:
        return CheckItem("model", Level.WARN, "perception mode 'oracle': the simulator's ground truth, SITL only")
    try:
        t0 = time.perf_counter()
        perception = CnnPerception(pc)
        t_load = time.perf_counter() - t0
        w, h = perception.size_px
        cam = config.camera
        frame = Frame(1, 0, np.zeros((cam.height_px, cam.width_px, 3), np.uint8))
        t1 = time.perf_counter()
        hm = perception.heatmaps(frame, np.zeros((7, h, w), np.float32))
        t_inf = time.perf_counter() - t1
    except TurbineLocError as exc:
        return CheckItem("model", Level.FAIL, str(exc))
    except Exception as exc:  # noqa: BLE001 - a broken model file: one line, not a traceback
        return CheckItem("model", Level.FAIL, f"{pc.model}: {type(exc).__name__}: {exc}")
    if hm.shape != (7, h, w) or not np.all(np.isfinite(hm)):
        return CheckItem("model", Level.FAIL, f"{pc.model}: heatmaps of shape {hm.shape}, or not finite")
    return CheckItem("model", Level.OK, f"{pc.model.name} ({pc.backend.value}) loaded in {t_load:.1f} s, one "
                                        f"inference {t_inf * 1e3:.0f} ms at {w}x{h}")


# ---- autopilot -----------------------------------------------------------------------------------------------
@dataclass
class _Stream:
    times: list[float]

    def rate_hz(self) -> float:
        t = self.times
        return (len(t) - 1) / (t[-1] - t[0]) if len(t) > 1 and t[-1] > t[0] else 0.0


async def _autopilot_items(config: AppConfig, options: CheckOptions) -> list[CheckItem]:
    from companion.io.mavsdk_link import MavsdkLink

    lc = config.connection
    if options.connect_timeout_s is not None:
        lc = replace(lc, connect_timeout_s=options.connect_timeout_s)
    link = MavsdkLink(lc)
    try:
        await link.connect()
    except TurbineLocError as exc:
        await link.close()
        return [CheckItem("heartbeat", Level.FAIL, str(exc))]
    items: list[CheckItem] = []
    try:
        trust = link.trust()
        ids = f"{trust.autopilot[0]}/{trust.autopilot[1]}" if trust.autopilot else "?"
        items.append(CheckItem("heartbeat", Level.OK, f"{link.autopilot_kind} autopilot {ids} on {lc.url}"))
        streams = {k: _Stream([]) for k in ("attitude", "position", "imu", "gps", "odometry")}
        origins: list[EkfOrigin] = []

        async def pump(gen: AsyncIterator[Any], on: Callable[[Any], None]) -> None:
            async with contextlib.aclosing(gen):  # type: ignore[type-var]
                async for item in gen:
                    on(item)

        def count(name: str) -> Callable[[Any], None]:
            return lambda _s: streams[name].times.append(time.monotonic())

        tasks = [asyncio.ensure_future(pump(gen, on)) for gen, on in (
            (link.attitude(), count("attitude")), (link.position(), count("position")), (link.imu(), count("imu")),
            (link.gps(), count("gps")), (link.reset_counter(), count("odometry")), (link.origin(), origins.append))]
        t0 = time.monotonic()
        next_request = t0
        while time.monotonic() - t0 < options.listen_s:
            if not origins and time.monotonic() >= next_request:
                link.request_origin()
                next_request += 1.0
            await asyncio.sleep(0.05)
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        items += _origin_items(config, origins, options.listen_s)
        items += _rate_items(config, streams)
        items.append(_timesync_item(config, link))
        if link.trust().rogue_autopilots:
            items.append(CheckItem("autopilots", Level.FAIL, "another component claims to be an autopilot: "
                                   + ", ".join(f"{r[0]}/{r[1]}" for r in link.trust().rogue_autopilots)))
        if link.autopilot_kind == "PX4":
            items += px4_items(await link.read_params(PX4_PARAMS))
        else:
            items += ardupilot_items(await link.read_params(ARDUPILOT_PARAMS))
    finally:
        await link.close()
    return items


def _origin_items(config: AppConfig, origins: list[EkfOrigin], listen_s: float) -> list[CheckItem]:
    if not origins:
        return [CheckItem("EKF origin", Level.FAIL, f"no GPS_GLOBAL_ORIGIN within {listen_s:g} s: the autopilot has "
                                                    "no EKF origin yet (no GNSS fix since boot?); the app will not "
                                                    "send until it has one")]
    p = origins[-1].point
    items = [CheckItem("EKF origin", Level.OK, f"{p.lat_deg:.7f} {p.lon_deg:.7f} {p.alt_m:.1f} m")]
    if config.home is not None:
        d = origin_distance_m(config.home, p)
        limit = config.origin.home_mismatch_warn_m
        level = Level.WARN if d > limit else Level.OK
        items.append(CheckItem("[home]", level, f"{d:.1f} m from the EKF origin (warn above {limit:g} m; the app "
                                                "uses the autopilot's)"))
    return items


def _rate_items(config: AppConfig, streams: dict[str, _Stream]) -> list[CheckItem]:
    r = config.connection.rates
    wanted = {"attitude": r.attitude_quaternion_hz, "position": r.position_velocity_ned_hz, "imu": r.imu_hz,
              "gps": r.raw_gps_hz, "odometry": r.odometry_hz}
    messages = {"attitude": "ATTITUDE_QUATERNION", "position": "LOCAL_POSITION_NED", "imu": "HIGHRES_IMU",
                "gps": "GPS_RAW_INT", "odometry": "ODOMETRY"}
    items = []
    for name, s in streams.items():
        hz, want = s.rate_hz(), wanted[name]
        msg = f"{hz:.1f} Hz" + (f" (asked {want:g} Hz)" if want > 0 else "")
        vital = name in ("attitude", "position")
        if want > 0 and hz < RATE_FAIL_FRACTION * want and vital:
            level = Level.FAIL
        elif (want > 0 and hz < RATE_WARN_FRACTION * want) or hz == 0.0:
            level = Level.WARN
        else:
            level = Level.OK
        items.append(CheckItem(f"rate {messages[name]}", level, msg))
    return items


def _timesync_item(config: AppConfig, link: Any) -> CheckItem:
    trust = link.trust()
    if not config.connection.timesync:
        return CheckItem("TIMESYNC", Level.WARN, "off ([connection] timesync): PX4 stamps the estimates on arrival")
    if trust.timesync_suspect:
        s = trust.stranger_timesync_from or (0, 0)
        return CheckItem("TIMESYNC", Level.FAIL, f"answered by {s[0]}/{s[1]}, not the autopilot")
    if trust.timesync_usec is None:
        return CheckItem("TIMESYNC", Level.WARN, "no answer from the autopilot yet: it stamps the estimates on "
                                                 "arrival until it has one")
    return CheckItem("TIMESYNC", Level.OK, "the autopilot answers")
