"""``companion run``: the asyncio program on the drone.

One supervised task per stream under a :class:`asyncio.TaskGroup`::

    MAVSDK attitude / position (autopilot component only) --> gate --> TelemetryBuffer (position smoothed)
    MAVSDK connection / home / flight state                 --> log
    GPS_GLOBAL_ORIGIN (EKF origin), link losses, EKF resets --> OriginWatch: the turbine placed about the origin;
                   nothing sent without one; a new origin re-initialises (companion.app.origin_watch)
    frame source (SITL stream or OpenCV thread)                   --> LatestFrame (newest only)
    keyframe loop: newest frame + telemetry at its capture time --> pipeline (worker thread: prior, CNN,
                   search, iSAM2) --> publisher.on_keyframe (gate, health)
    publish loop (steady rate): telemetry now --> publisher.estimate --> MAVSDK mocap
    health events --> STATUSTEXT;  everything --> SessionRecorder (MCAP, its own writer thread)

A stream task that fails is logged in one line and restarted; it never takes the flight loop down.
The link counts as alive while any message of the bound autopilot arrives (``LinkTrust.last_heard_usec``),
not only while MAVSDK's heartbeat timer says so. What may be sent is guarded by
:class:`~companion.app.telemetry_intake.TelemetryIntake` (implausible telemetry, stale telemetry, a stranger's
TIMESYNC: see there).
SIGINT/SIGTERM stop sending, cancel the tasks, flush the log and return.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import signal
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import asdict, dataclass, field, is_dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.app.origin_watch import OriginEvent, OriginWatch
from companion.app.perception import make_perception
from companion.app.pipeline import FrameSkipped, LocalisationPipeline
from companion.app.publisher import Estimate, EstimatePublisher
from companion.app.session_log import attach_log_handler, detach_log_handler, log_frame, log_keyframe, log_reinit
from companion.app.telemetry_intake import SendDecision, TelemetryIntake
from companion.core.frames import GeodeticPoint, Pose, geodetic_to_ned
from companion.core.gnss_anchor import GnssAnchor
from companion.core.health import HealthInputs, HealthState, HealthStatus
from companion.core.origin import EkfOrigin, TurbineSite
from companion.core.telemetry_filter import PositionSmoother
from companion.errors import TurbineLocError, ValidationError
from companion.io import log_schema as ls
from companion.io.config import AppConfig, OutputMode
from companion.io.frame_source import (
    LatestFrame,
    OpenCvFrameSource,
    SourceKind,
    TcpFrameSource,
    monotonic_usec,
)
from companion.io.sd_notify import SystemdNotifier
from companion.io.telemetry import AttitudeSample, PositionSample, TelemetryBuffer

log = logging.getLogger(__name__)

#: How old (s) the latest GPS_RAW_INT may be for its ``fix_type`` to vouch for a keyframe's RTK pass-through:
#: PX4 streams GPS_RAW_INT at 1-10 Hz (5 Hz on the mock), so 2 s is several missed messages; older, the
#: receiver's state is unknown and the graph's estimate is sent.
GNSS_FIX_MAX_AGE_S = 2.0


@dataclass
class RunStats:
    """Counters of one run (printed at exit and logged)."""

    frames: int = 0
    frames_rejected: int = 0
    keyframes: int = 0
    estimates_sent: int = 0
    estimates_suppressed: int = 0
    #: estimates not sent because the telemetry was doubted or too old (TelemetryIntake.guard), by reason
    estimates_guarded: dict[str, int] = field(default_factory=dict)
    estimates_inflated: int = 0
    #: keyframes computed while the EKF origin changed (their frame is gone), dropped
    keyframes_dropped_origin: int = 0
    send_errors: int = 0
    task_restarts: dict[str, int] = field(default_factory=dict)
    keyframe_latency_ms: list[float] = field(default_factory=list)


@dataclass(frozen=True)
class TickEstimate:
    """What one publish tick sends (:func:`estimate_to_send`): ``estimate``, or None and why: ``suppressed`` (the
    publisher has none: not locked, or health stops it) or ``held`` (the intake's guard stopped it: the first
    word of its reason; or ``"origin"``: the EKF origin's frame is unknown or stale). ``inflated``: the guard's
    covariance inflation for doubtful inputs was added to the estimate."""

    estimate: Estimate | None
    suppressed: bool = False
    held: str | None = None
    inflated: bool = False


def estimate_to_send(
    publisher: EstimatePublisher, decision: SendDecision, time_usec: int, T_world_body: Pose,
    frame_current: bool = True,
) -> TickEstimate:
    """One publish tick's estimate from the telemetry pose to publish (``TelemetryIntake.pose_to_publish``) and the
    intake's guard ``decision``: the publisher's estimate of it, held when the guard says not to send or when the
    frame is not ``frame_current`` (checked in that order), else with the guard's inflation added. ``companion run``
    and the simulator's offline flights (``sitl.offline.tick_estimate``) make each tick with it."""
    est = publisher.estimate(time_usec, T_world_body)
    if est is None:
        return TickEstimate(None, suppressed=True)
    if not decision.send:
        return TickEstimate(None, held=decision.reason.split(" ")[0])
    if not frame_current:
        return TickEstimate(None, held="origin")
    if decision.inflation_6x6 is not None:  # doubtful inputs: the covariance grows (TelemetryIntake)
        return TickEstimate(replace(est, covariance_6x6=est.covariance_6x6 + decision.inflation_6x6), inflated=True)
    return TickEstimate(est)


async def supervise(name: str, make: Callable[[], Awaitable[None]], stats: RunStats, backoff_s: float = 0.5) -> None:
    """Run ``make()`` until cancelled; on failure log one line and start it again after ``backoff_s``."""
    while True:
        try:
            await make()
            return
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # noqa: BLE001 - a stream must never take the flight loop down
            stats.task_restarts[name] = stats.task_restarts.get(name, 0) + 1
            msg = str(exc) if isinstance(exc, TurbineLocError) else f"{type(exc).__name__}: {exc}"
            log.error("task %s failed (%s); restarting", name, msg)
            await asyncio.sleep(backoff_s)


def _jsonable(obj: Any) -> Any:
    if is_dataclass(obj) and not isinstance(obj, type):
        return {k: _jsonable(v) for k, v in asdict(obj).items()}
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "value") and hasattr(obj, "name"):
        return obj.value
    if isinstance(obj, float | int | str | bool) or obj is None:
        return obj
    return repr(obj)


def config_metadata(config: AppConfig) -> dict[str, str]:
    """The config as MCAP metadata: one JSON string per section."""
    out = {"source": str(config.source)}
    for k, v in vars(config).items():
        if k != "source":
            out[k] = json.dumps(_jsonable(v))
    return out


class CompanionApp:
    """The wired-up app. ``run()`` returns when ``stop()`` is called (or a signal arrives)."""

    def __init__(self, config: AppConfig) -> None:
        from companion.io.mavsdk_link import MavsdkLink

        self.config = config
        self.stats = RunStats()
        self.link = MavsdkLink(config.connection)
        self.buffer = TelemetryBuffer()
        self.smoother = PositionSmoother(config.smoother)
        self.anchor = GnssAnchor(config.anchor)  # telemetry without what the autopilot fused from us
        # the gate sees the telemetry as the autopilot sent it; the anchor only what the gate accepted
        self.intake = TelemetryIntake(self.buffer, self.smoother, config.telemetry, config.output.max_telemetry_age_s,
                                      attitude_transform=self._anchored_attitude,
                                      position_transform=self._anchored_position)
        self.slot = LatestFrame()
        perception = make_perception(config.perception, config.camera, config.turbine.skeleton())
        self.pipeline = LocalisationPipeline.from_config(config, perception)
        self.publisher = EstimatePublisher(config.filter, config.health)
        self.recorder = self._open_recorder()
        self._stop = asyncio.Event()
        self._connected = False
        self._disconnected_at: int | None = monotonic_usec()
        self._visible = 0.0
        self._reinit_requested = False
        # (EKF resets, gate re-anchors) when the link last dropped while tracking: unchanged at the reinit means
        # the autopilot's frame stayed put, so the correction is carried over the blip (publisher.reinit_seed)
        self._blip: tuple[int, int] | None = None
        self._path: list[np.ndarray] = []
        self._telemetry_logged_usec = -1  # /pose/telemetry: one time series, its stamps increasing
        self._camera_size = (config.camera.width_px, config.camera.height_px)
        self._home: tuple[float, float, float] | None = None
        self._flight: tuple[bool, bool, str] | None = None
        self._gps_count = 0
        self._gps_fix: tuple[int, int] | None = None  # (monotonic_usec received, GPS_RAW_INT fix_type)
        self._last_sent_usec: int | None = None  # time stamps sent increase strictly
        self._active: bool | None = None  # what our HEARTBEAT's system_status says (None: MAVSDK's UNINIT)
        site = config.site or TurbineSite(base_ned_m=config.turbine.base_ned_m, reference=config.home)
        self.origin = OriginWatch(config.origin, site, config.home)
        self._epoch_applied = 0  # the OriginWatch epoch the estimator's state belongs to
        self._telemetry_carried_usec: int | None = None  # the newest telemetry when a new frame emptied the buffer
        self._ap_boot_usec: int | None = None  # the autopilot's boot time in its newest ATTITUDE_QUATERNION
        self._texts: list[tuple[int, str]] = []  # STATUSTEXTs raised in stream handlers, sent by the publish loop
        self.notifier = SystemdNotifier()  # Type=notify: READY=1, WATCHDOG=1 from the publish loop (no-op outside)

    # ---- set-up ---------------------------------------------------------------------------------
    def _open_recorder(self):  # type: ignore[no-untyped-def]
        if not self.config.log.enabled:
            return None
        from companion.io.mcap_log import SessionRecorder

        path = self.config.log.path
        if path is None:
            stamp = time.strftime("%Y%m%d-%H%M%S")
            path = self.config.log.dir / f"session-{stamp}.mcap"
        path.parent.mkdir(parents=True, exist_ok=True)
        rec = SessionRecorder(path, self.config.log.recorder, session={"app": "companion run"})
        rec.add_metadata("config", config_metadata(self.config))
        rec.add_metadata(
            "model", {"path": str(self.config.perception.model), "mode": self.config.perception.mode.value}
        )
        log.info("recording session to %s", path)
        self._log_handler = attach_log_handler(rec, monotonic_usec)  # warnings onto the session's /log
        return rec

    def stop(self) -> None:
        self._stop.set()

    # ---- the program ----------------------------------------------------------------------------
    async def run(self) -> RunStats:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, self.stop)
        opencv_source: OpenCvFrameSource | None = None
        try:
            await self.link.connect()
            self._connected = True
            self._disconnected_at = None
            if self.recorder is not None:
                sk = self.pipeline.skeleton
                self.recorder.log_scene(ls.TOPIC_SCENE_TURBINE, monotonic_usec(), sk.points_ned_m)
            async with asyncio.TaskGroup() as tg:
                s = self.stats
                tg.create_task(supervise("attitude", lambda: self._pump(self.link.attitude(), self._on_attitude), s))
                tg.create_task(supervise("position", lambda: self._pump(self.link.position(), self._on_position), s))
                tg.create_task(supervise("connection", lambda: self._pump(self.link.connection(), self._on_link), s))
                tg.create_task(supervise("home", lambda: self._pump(self.link.home(), self._on_home), s))
                tg.create_task(supervise("origin", lambda: self._pump(self.link.origin(), self._on_origin), s))
                tg.create_task(supervise("gps", lambda: self._pump(self.link.gps(), self._on_gps), s))
                tg.create_task(supervise("imu", lambda: self._pump(self.link.imu(), self._on_imu), s))
                tg.create_task(supervise("resets", lambda: self._pump(self.link.reset_counter(), self._on_reset), s))
                tg.create_task(supervise("flight", lambda: self._pump(self.link.flight_state(), self._on_flight), s))
                st = self.config.stream
                if st.source is SourceKind.SITL:
                    src = TcpFrameSource(st.device, self.slot)
                    tg.create_task(supervise("frames", src.run, s))
                else:
                    opencv_source = OpenCvFrameSource(
                        st.source,
                        st.device,
                        self.slot,
                        st.latency_usec,
                        (self.config.camera.width_px, self.config.camera.height_px),
                    )
                    _check_capture_size(opencv_source, self.config)
                    opencv_source.start()
                tg.create_task(supervise("keyframes", self._keyframe_loop, s))
                tg.create_task(supervise("publish", self._publish_loop, s))
                await self._stop.wait()
                raise _ShutdownRequestError()
        except* _ShutdownRequestError:
            pass
        finally:
            self.notifier.stopping()
            if opencv_source is not None:
                opencv_source.stop()
            await self.link.close()
            if self.recorder is not None:
                detach_log_handler(self._log_handler)
                self.recorder.close()
                st_rec = self.recorder.stats()
                log.info("log closed: %s", st_rec)
        return self.stats

    async def _pump(self, stream: AsyncIterator[Any], handle: Callable[[Any], None]) -> None:
        async with contextlib.aclosing(stream):  # type: ignore[type-var]
            async for item in stream:
                handle(item)

    # ---- telemetry ------------------------------------------------------------------------------
    def _on_attitude(self, s: AttitudeSample) -> None:
        t_ap = s.autopilot_time_usec
        if t_ap is not None:  # its boot clock jumped back: it rebooted (and sets a new origin at its first fix)
            if self._ap_boot_usec is not None and t_ap < self._ap_boot_usec - 1_000_000:
                self._origin_events(self.origin.doubt(s.time_usec, "autopilot rebooted"))
            self._ap_boot_usec = t_ap
        self.intake.on_attitude(s)  # gated, then anchored: an implausible sample never reaches the buffer

    def _on_position(self, s: PositionSample) -> None:
        self.intake.on_position(s)  # gated, then anchored, then smoothed

    def _anchored_attitude(self, s: AttitudeSample) -> AttitudeSample:
        # the anchor takes every stream on the autopilot's own clock (its messages' time fields): one clock for all
        q = self.anchor.attitude(_ap_time(s), np.asarray(s.q_wxyz))  # less the heading the autopilot fused
        return replace(s, q_wxyz=(float(q[0]), float(q[1]), float(q[2]), float(q[3])))

    def _anchored_position(self, s: PositionSample) -> PositionSample:
        p = self.anchor.position(_ap_time(s), np.asarray(s.pos_ned_m), np.asarray(s.vel_ned_m_s))
        return replace(s, pos_ned_m=(float(p[0]), float(p[1]), float(p[2])))  # less the offset it fused

    def _on_link(self, c: Any) -> None:
        self._connected = bool(c.connected)
        self._disconnected_at = None if c.connected else c.time_usec
        self._origin_events(self.origin.on_link(int(c.time_usec), bool(c.connected)))
        if c.connected:
            log.info("autopilot link up")
        else:
            log.warning("autopilot link lost")

    def _on_home(self, h: Any) -> None:
        if self._home != (h.lat_deg, h.lon_deg, h.alt_m):
            self._home = (h.lat_deg, h.lon_deg, h.alt_m)
            log.info("home position lat %.7f lon %.7f alt %.1f m", *self._home)
            self._diagnostics(
                h.time_usec or monotonic_usec(), "home", {"lat_deg": h.lat_deg, "lon_deg": h.lon_deg, "alt_m": h.alt_m}
            )

    def _on_imu(self, m: Any) -> None:
        self.anchor.gyro(_ap_time(m), np.asarray(m.gyro_frd_rad_s))

    def _on_reset(self, r: tuple[int, int]) -> None:
        resets = self.anchor.resets
        self.anchor.reset_counter(*r)
        if self.anchor.resets != resets:  # the autopilot's estimate steps now: not a fault for the telemetry gate
            self.intake.expect_step()
            self._origin_events(self.origin.on_reset(r[0]))  # PX4 also steps it when it resets its origin

    # ---- the EKF origin -------------------------------------------------------------------------
    def _on_origin(self, o: EkfOrigin) -> None:
        self._origin_events(self.origin.on_origin(o))
        p = o.point
        self._diagnostics(o.time_usec, "origin", {"lat_deg": p.lat_deg, "lon_deg": p.lon_deg, "alt_m": p.alt_m,
                                                  "epoch": self.origin.epoch})

    def _origin_events(self, events: list[OriginEvent]) -> None:
        for ev in events:
            log.log(logging.WARNING if ev.severity <= 4 else logging.INFO, "origin: %s", ev.text)
            if ev.statustext:
                self._texts.append((ev.severity, ev.text))
        if self.origin.epoch != self._epoch_applied:
            self._apply_origin()

    def _apply_origin(self) -> None:
        """A new frame (the first origin, or a changed one): place the turbine about it and start the estimator
        afresh; nothing measured or corrected in the old frame survives (keyframes in flight are dropped)."""
        base = self.origin.turbine_base_ned_m()
        assert base is not None
        turbine = replace(self.config.turbine, base_ned_m=(float(base[0]), float(base[1]), float(base[2])))
        cfg = replace(self.config, turbine=turbine)
        self.pipeline = LocalisationPipeline.from_config(cfg, self.pipeline.perception)
        if self._epoch_applied:  # the autopilot's frame changed: its correction and health start afresh
            counter = self.publisher.reset_counter + 1
            self.publisher = EstimatePublisher(cfg.filter, cfg.health)
            self.publisher.reset_counter = counter
        # The first origin keeps the publisher: no keyframe reaches it before an origin (the keyframe loop waits
        # for one), so it holds health alone, already past WAITING_FOR_AUTOPILOT (a new one said it again).
        # The link did not stop with the frame change: health's telemetry age carries on from the old buffer's
        # newest sample until the new buffer has one (else one tick said "telemetry stale").
        self._telemetry_carried_usec = self.buffer.latest_time_usec()
        self.buffer = TelemetryBuffer()
        self.smoother = PositionSmoother(cfg.smoother)
        self.anchor = GnssAnchor(cfg.anchor)
        self.intake = TelemetryIntake(self.buffer, self.smoother, cfg.telemetry, cfg.output.max_telemetry_age_s,
                                      attitude_transform=self._anchored_attitude,
                                      position_transform=self._anchored_position)
        self._reinit_requested = False
        self._blip = None
        self._visible = 0.0
        self._epoch_applied = self.origin.epoch
        log.info("turbine base at %.1f %.1f %.1f m NED about the EKF origin (frame %d)", *base, self._epoch_applied)
        if self.recorder is not None:
            self.recorder.log_scene(ls.TOPIC_SCENE_TURBINE, monotonic_usec(), self.pipeline.skeleton.points_ned_m)

    def _on_gps(self, g: Any) -> None:
        self._gps_count += 1
        self._gps_fix = (monotonic_usec(), int(g.fix_type))
        # the anchor's GNSS fixes: a 3D fix within EKF2_REQ_EPH (3 m), the fix PX4 itself asks before it uses one
        # (without a fix a receiver still reports its last or a zero position: the anchor then holds its offset)
        origin = self.origin.origin if self.origin.send_allowed else None  # the local frame is about the EKF origin
        if (origin is not None and g.has_3d_fix and math.isfinite(g.h_acc_m) and g.h_acc_m <= 3.0
                and (g.lat_deg or g.lon_deg)):
            try:
                fix = geodetic_to_ned(GeodeticPoint(g.lat_deg, g.lon_deg, g.alt_amsl_m), origin)
            except TurbineLocError:
                fix = None
            if fix is not None:
                self.anchor.gnss(_ap_time(g), fix)
        if self._gps_count % 25 == 1:  # ~5 s at 5 Hz: GNSS quality for the log, not for the estimator
            self._diagnostics(g.time_usec, "gps", {"h_acc_m": g.h_acc_m, "v_acc_m": g.v_acc_m, "hdop": g.hdop})

    def _fix_type(self) -> int | None:
        """The latest GPS_RAW_INT ``fix_type`` if received within :data:`GNSS_FIX_MAX_AGE_S`, else None (an RTK
        class then sends the graph's estimate, ``KeyframeEstimator.add_keyframe``)."""
        if self._gps_fix is None or monotonic_usec() - self._gps_fix[0] > GNSS_FIX_MAX_AGE_S * 1e6:
            return None
        return self._gps_fix[1]

    def _on_flight(self, f: Any) -> None:
        state = (f.armed, f.in_air, f.flight_mode)
        if state != self._flight:
            self._flight = state
            log.info("vehicle armed=%s in_air=%s mode=%s", *state)
            self._diagnostics(
                f.time_usec or monotonic_usec(),
                "vehicle",
                {"armed": f.armed, "in_air": f.in_air, "mode": f.flight_mode},
            )

    def _diagnostics(self, t: int, name: str, values: dict[str, Any]) -> None:
        if self.recorder is not None:
            self.recorder.log_diagnostics(t, name, values)

    # ---- keyframes ------------------------------------------------------------------------------
    async def _keyframe_loop(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            frame = await self.slot.wait(0.5)
            if frame is None:
                continue
            self.stats.frames += 1
            if self.origin.origin is None:  # the turbine cannot be placed yet
                continue
            epoch = self._epoch_applied
            lookup = self.buffer.pose_at(frame.time_usec)
            if lookup.T_world_body is None:
                log.debug("frame %d: no telemetry pose (%s)", frame.seq, lookup.status.value)
                continue
            T_tel = lookup.T_world_body
            if self._reinit_requested:
                self._reinit_requested = False
                continuous = self._blip == (self.anchor.resets, self.intake.gate.reanchored)
                self._blip = None
                seed = self.publisher.reinit_seed(frame.time_usec, T_tel, frame_continuous=continuous)
                self.pipeline.reinitialise(seed)
                if self.recorder is not None:
                    log_reinit(self.recorder, frame.time_usec, seed)
            try:
                out = await loop.run_in_executor(None, self.pipeline.process, frame, T_tel, self._fix_type())
            except ValidationError as exc:  # a bad frame is skipped, never turned into a pose
                self.stats.frames_rejected += 1
                if self.stats.frames_rejected == 1 or self.stats.frames_rejected % 100 == 0:
                    log.error("frame rejected (%d so far): %s", self.stats.frames_rejected, exc)
                continue
            if epoch != self._epoch_applied:  # the EKF origin changed meanwhile: measured in the old frame
                self.stats.keyframes_dropped_origin += 1
                continue
            rec = self.recorder
            if rec is not None:
                gt = frame.meta.get("T_world_cam")  # SITL only: the simulator's truth rides on its frames
                T_bc = self.pipeline.T_body_cam
                T_gt = None if gt is None else Pose.from_matrix(np.asarray(gt, dtype=np.float64)) @ T_bc.inverse()
                img = frame.jpeg if frame.jpeg else frame.rgb
                log_frame(rec, frame.time_usec, img, T_tel, T_bc, self.pipeline.cam, T_gt)
            if isinstance(out, FrameSkipped):
                self._visible = out.prior_visible_fraction
                continue
            self._visible = self.pipeline.prior_visible_fraction(out.T_world_body)
            now = monotonic_usec()
            latency_ms = (now - frame.time_usec) / 1e3
            self.stats.keyframes += 1
            self.stats.keyframe_latency_ms.append(latency_ms)
            verdict = self.publisher.on_keyframe(out, self._health_inputs(now))
            await self._after_health(verdict.health)
            if rec is not None:
                gate = verdict.gate.outcome.value
                log_keyframe(rec, out, self._camera_size, latency_ms, gate, self._path, self.pipeline.cam_hm)

    # ---- health & publishing --------------------------------------------------------------------
    def _health_inputs(self, now: int) -> HealthInputs:
        # The link is judged by what arrives from the autopilot (any message of its component), not by MAVSDK's
        # heartbeat timer alone: random datagrams once made MAVSDK miss 3 s of heartbeats while 50 Hz telemetry
        # kept coming, and the app dropped its correction for nothing.
        heard = self.link.trust().last_heard_usec
        hb_age = math.inf if heard is None else max(0.0, (now - heard) / 1e6)
        latest = self.buffer.latest_time_usec()
        if latest is None:
            latest = self._telemetry_carried_usec
        tel_age = math.inf if latest is None else max(0.0, (now - latest) / 1e6)
        return HealthInputs(now, hb_age, tel_age, self._visible)

    async def _after_health(self, status: HealthStatus) -> None:
        for ev in status.events:
            # once per change, at the level of its STATUSTEXT severity (TRACKING: INFO, DEGRADED: WARNING, LOST: ERROR)
            log.log(_LOG_LEVEL.get(int(ev.severity), logging.INFO), "health: %s -> %s (%s)", ev.previous.name,
                    ev.state.name, ev.reason)
            if ev.state is HealthState.WAITING_FOR_AUTOPILOT and ev.previous in (HealthState.TRACKING,
                                                                                 HealthState.DEGRADED):
                self._blip = (self.anchor.resets, self.intake.gate.reanchored)
            self.notifier.status(f"{ev.state.name}: {ev.reason}")
            if self.recorder is not None:
                self.recorder.log_health(ev.time_usec, ev.state, status.quality_percent, ev.reason)
            if self.config.output.status_text:
                from companion.io.mavsdk_link import StatusSeverity

                try:
                    await self.link.send_status_text(StatusSeverity(int(ev.severity)), ev.text)
                except TurbineLocError as exc:
                    log.warning("status text not sent: %s", exc)
        if status.reinitialise:
            self._reinit_requested = True

    async def _publish_loop(self) -> None:
        period = 1.0 / self.config.output.rate_hz
        next_t = time.monotonic()
        while True:
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            else:
                next_t = time.monotonic()  # fell behind: do not burst
            self.notifier.ready("publishing loop running")  # once: connected, tasks started, first tick
            self.notifier.watchdog()  # only from here: a stalled publish loop stops the pings (WatchdogSec)
            now = monotonic_usec()
            if self.origin.request_due(now):  # PX4 announces an origin change once: ask again now and then
                self.origin.requested(now)
                try:
                    self.link.request_origin()
                except TurbineLocError as exc:
                    log.debug("origin request not sent: %s", exc)
            texts, self._texts = tuple(self._texts), []
            await self._status_texts(texts)
            status = self.publisher.tick(self._health_inputs(now))
            await self._after_health(status)
            decision = self.intake.guard(now, self.link.trust())
            await self._status_texts(decision.texts)
            active = status.send_allowed and decision.send and self.origin.send_allowed
            if active != self._active:  # our HEARTBEAT: MAV_STATE_ACTIVE while estimates go out, else STANDBY
                self._active = active
                self.link.set_system_status(4 if active else 3)
            lookup = self.intake.pose_to_publish(now, self._last_sent_usec)  # at most max_telemetry_age_s old
            if lookup is None or lookup.T_world_body is None:
                continue
            if self.recorder is not None and lookup.time_usec > self._telemetry_logged_usec:
                # a tick that falls back to an older sample's own time (pose_to_publish) re-logs nothing: the
                # channel's log times stay monotonic (issue 22)
                self._telemetry_logged_usec = lookup.time_usec
                self.recorder.log_pose(ls.TOPIC_POSE_TELEMETRY, lookup.time_usec, lookup.T_world_body)
            frame_current = self.origin.send_allowed and self.origin.epoch == self._epoch_applied
            tick = estimate_to_send(self.publisher, decision, lookup.time_usec, lookup.T_world_body, frame_current)
            if tick.estimate is None:
                if tick.suppressed:
                    self.stats.estimates_suppressed += 1
                elif tick.held is not None:
                    self.stats.estimates_guarded[tick.held] = self.stats.estimates_guarded.get(tick.held, 0) + 1
                continue
            if tick.inflated:
                self.stats.estimates_inflated += 1
            await self._send(tick.estimate)

    async def _status_texts(self, texts: tuple[tuple[int, str], ...]) -> None:
        if not texts or not self.config.output.status_text:
            return
        from companion.io.mavsdk_link import StatusSeverity

        for severity, text in texts:
            try:
                await self.link.send_status_text(StatusSeverity(severity), text)
            except TurbineLocError as exc:
                log.warning("status text not sent: %s", exc)

    async def _send(self, est: Estimate) -> None:
        out = self.config.output
        cov21 = est.covariance_urt21()
        try:
            if out.mode is OutputMode.VISION_POSITION_ESTIMATE:
                await self.link.send_vision_position_estimate(
                    est.time_usec, est.T_world_body.t, est.rpy_rad, cov21, est.reset_counter
                )
            else:
                from companion.io.mavsdk_link import OdometryFrame as LinkFrame

                await self.link.send_odometry(
                    est.time_usec,
                    est.T_world_body.t,
                    est.T_world_body.q_wxyz,
                    frame=LinkFrame[out.odometry_frame.name],
                    pose_covariance=cov21,
                    reset_counter=est.reset_counter,
                    quality_percent=max(1, est.quality_percent),
                )
        except TurbineLocError as exc:
            self.stats.send_errors += 1
            log.warning("estimate not sent: %s", exc)
            return
        self.stats.estimates_sent += 1
        self._last_sent_usec = est.time_usec
        self.anchor.start()
        if self.recorder is not None:
            self.recorder.log_pose(ls.TOPIC_POSE_PUBLISHED, est.time_usec, est.T_world_body)
            self.recorder.log_estimate_sent(est.time_usec, est.T_world_body.t, est.rpy_rad, cov21, est.reset_counter)


#: MAV_SEVERITY (health events' STATUSTEXT severity) -> logging level
_LOG_LEVEL = {0: logging.CRITICAL, 1: logging.CRITICAL, 2: logging.CRITICAL, 3: logging.ERROR, 4: logging.WARNING,
              5: logging.INFO, 6: logging.INFO, 7: logging.DEBUG}


def _check_capture_size(src: OpenCvFrameSource, config: AppConfig) -> None:
    """The source was asked for the calibration's size; say at once (not at every frame) if it opened at another."""
    if src.kind is SourceKind.FILE:
        return
    import cv2

    got = (int(src.cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(src.cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
    want = (config.camera.width_px, config.camera.height_px)
    if got != want and got != (0, 0):
        log.error("camera %s opened at %dx%d, the calibration is %dx%d: every frame will be refused (set the "
                  "capture size the driver supports, or calibrate at it; companion check)", src.device, *got, *want)


def _ap_time(s: Any) -> int:
    """A telemetry sample's time on the autopilot's clock where the message carries one, else as mapped."""
    t = getattr(s, "autopilot_time_usec", None)
    return int(t) if t is not None else int(s.time_usec)


class _ShutdownRequestError(Exception):
    """Raised inside the task group to cancel every task on stop."""


def run_companion(config: AppConfig) -> RunStats:
    """Run the app until SIGINT/SIGTERM; returns the run's counters."""

    async def main() -> RunStats:
        app = CompanionApp(config)
        return await app.run()

    return asyncio.run(main())
