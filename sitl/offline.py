"""``sitl fly --offline``: the companion's pipeline driven in-process on simulated time.

The same :class:`~companion.app.pipeline.LocalisationPipeline` and
:class:`~companion.app.publisher.EstimatePublisher` as ``companion run``, fed with rendered frames and
GPS/IMU-corrupted telemetry on simulated time: deterministic for a scenario seed, and as fast as the CPU allows
(no real-time pacing), for long flights and sweeps.

The telemetry takes the live app's path (issue 20: offline must validate what runs live): the autopilot's
ATTITUDE_QUATERNION and LOCAL_POSITION_NED, sampled at the mock autopilot's stream rates
(:class:`sitl.mock_autopilot.StreamRates`: 50 Hz and 30 Hz, PX4's onboard-link rates), go through the same
:class:`~companion.app.telemetry_intake.TelemetryIntake` (the plausibility gate, then the position smoother, then
the :class:`~companion.io.telemetry.TelemetryBuffer`) on a clock that is the simulated time; each frame takes its
pose from the buffer at its capture time, and each publish tick asks the intake's guard whether it may send and
its ``pose_to_publish`` what it is built on, as ``companion run`` does. What the live path has and this one
has not: the link (no latency, no loss: every sample arrives at its own time), and the GNSS anchor (open loop:
the autopilot fuses nothing here, so there is nothing to remove; the closed loop is :mod:`sitl.closed_loop`).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.app.perception import make_perception
from companion.app.pipeline import FrameSkipped, KeyframeOutput, LocalisationPipeline
from companion.app.publisher import Estimate, EstimatePublisher, KeyframeVerdict
from companion.app.runner import estimate_to_send
from companion.app.telemetry_intake import TelemetryIntake
from companion.core.frames import FloatArray, Pose
from companion.core.health import HealthInputs, HealthStatus
from companion.core.telemetry_filter import PositionSmoother
from companion.io.config import AppConfig
from companion.io.frame_source import Frame
from companion.io.telemetry import AttitudeSample, PoseLookup, PositionSample, TelemetryBuffer
from companion.progress import progress
from sitl.gps_imu_error import ErrorModel
from sitl.mock_autopilot import StreamRates
from sitl.scenario import Scenario
from sitl.session_record import OfflineSession
from sitl.sim_camera import SimCamera

log = logging.getLogger(__name__)

#: With ``run_offline(start_s=)`` the telemetry streams this long before the first frame: the position smoother
#: (``tau_s`` 5 s) has settled, as an app started mid-flight would have it after 10 s of listening.
TELEMETRY_WARMUP_USEC = 10_000_000


@dataclass(frozen=True)
class PosedSample:
    """A pose at a flight time (microseconds since the flight's start)."""

    t_usec: int
    T_world_body: Pose
    #: Estimates only: the covariance sent with it, x, y, z (m^2), roll, pitch, yaw (rad^2); None: unknown.
    covariance_6x6: FloatArray | None = None


@dataclass
class FlightRecord:
    """What a flight produced, in flight time: the inputs to scoring (live and offline runs alike)."""

    groundtruth: list[PosedSample] = field(default_factory=list)
    telemetry: list[PosedSample] = field(default_factory=list)
    #: what the companion alone makes of the telemetry (position smoothed, no images), at the publish ticks
    telemetry_smoothed: list[PosedSample] = field(default_factory=list)
    estimates: list[PosedSample] = field(default_factory=list)
    reset_counters: list[int] = field(default_factory=list)
    keyframe_latency_ms: list[float] = field(default_factory=list)
    #: the same keyframes' CPU time (ms of ``time.process_time``, all threads): what load on the machine cannot inflate
    keyframe_cpu_ms: list[float] = field(default_factory=list)
    keyframes: int = 0
    frames: int = 0
    publish_ticks: int = 0
    health_events: list[str] = field(default_factory=list)
    #: estimates the telemetry intake's guard held back (doubted or stale telemetry), offline only
    estimates_guarded: int = 0
    #: estimates sent (also counted when ``run_offline(keep_poses=False)`` keeps no :attr:`estimates`)
    estimates_sent: int = 0
    wall_s: float = 0.0
    #: Every keyframe from the first lock on: (flight time us, refused by the app, its correction good), from
    #: :func:`refused_good_correction`.
    keyframe_refusals: list[tuple[int, bool, bool]] = field(default_factory=list)

    def refused_good_corrections(self) -> dict[str, float | int]:
        """How long good corrections were refused, after the first lock (for the report):

        ``refused_good_corrections_s``, the total time from a keyframe whose good correction was refused to the
        next keyframe the app took; ``refused_good_corrections_max_s``, the longest such stretch;
        ``refused_good_keyframes``, how many keyframes were refused although good. Measured against the ground
        truth, so in ``sitl`` only.
        """
        total, longest, n = 0.0, 0.0, 0
        start: int | None = None
        for t_usec, refused, good in self.keyframe_refusals:
            if refused and good:
                n += 1
                if start is None:
                    start = t_usec
            elif not refused and start is not None:
                total += (t_usec - start) * 1e-6
                longest = max(longest, (t_usec - start) * 1e-6)
                start = None
        if start is not None and self.keyframe_refusals:
            span = (self.keyframe_refusals[-1][0] - start) * 1e-6
            total, longest = total + span, max(longest, span)
        return {
            "refused_good_corrections_s": round(total, 3),
            "refused_good_corrections_max_s": round(longest, 3),
            "refused_good_keyframes": n,
        }


def refused_good_correction(
    out: KeyframeOutput, gate_accepted: bool, T_world_body_sent: Pose, T_world_body_true: Pose
) -> tuple[bool, bool]:
    """(refused, good) for one keyframe: did the app refuse the correction it asked for, and was it good?

    Refused: the graph's innovation gate or fit check dropped its image, or the correction filter's gate or
    plausibility bound refused the keyframe. The correction it asked for is the pose its image alone fitted
    (``T_world_body_refused``) when the graph refused it, else the graph's optimised pose. Good: that pose is
    clearly nearer the truth than the pose being sent (corrected telemetry) at its time: nearer by at least
    0.1 m and a quarter of the sent pose's error, so that noise on a right estimate does not count.
    """
    refused = out.image_rejected or not gate_accepted
    asked = out.T_world_body_refused if out.T_world_body_refused is not None else out.T_world_body
    e_asked = float(np.linalg.norm(asked.t - T_world_body_true.t))
    e_sent = float(np.linalg.norm(T_world_body_sent.t - T_world_body_true.t))
    good = e_asked + max(0.1, 0.25 * e_sent) < e_sent
    return refused, good


def frame_ticker(
    end_usec: int, frame_dt_usec: int, desc: str, enabled: bool
) -> tuple[Callable[[], None], Callable[[], None]]:
    """(tick, close) of a progress bar over the camera frames of a flight ``[0, end_usec]``, drawn only when
    ``enabled`` and stderr is a terminal (:func:`companion.progress.progress`); otherwise both do nothing."""
    n = end_usec // frame_dt_usec + 1
    bar = iter(progress(range(n), n, desc, enabled))

    def tick() -> None:
        next(bar, None)

    def close() -> None:
        getattr(bar, "close", lambda: None)()

    return tick, close


def gnss_fix_type(errors: ErrorModel, t_usec: int) -> int:
    """The GPS_RAW_INT ``fix_type`` the receiver reports at ``t_usec`` (what ``companion run`` passes each
    keyframe): :meth:`ErrorModel.fix_type_at` (6 RTK fixed for the ``rtk`` class, 3 for ``standard``, 0 in an
    outage)."""
    return errors.fix_type_at(t_usec)


def run_offline(
    scenario: Scenario,
    config: AppConfig,
    duration_s: float | None = None,
    keep_outputs: bool = False,
    session_path: Path | None = None,
    show_progress: bool = False,
    on_tick: Callable[[int, PosedSample | None], None] | None = None,
    keep_poses: bool = True,
    camera: SimCamera | None = None,
    record: FlightRecord | None = None,
    start_s: float | None = None,
    on_keyframe: Callable[[KeyframeOutput, KeyframeVerdict], None] | None = None,
) -> tuple[FlightRecord, list[KeyframeOutput]]:
    """Fly ``scenario`` on simulated time with the companion pipeline configured by ``config``; with
    ``session_path``, record the session MCAP there (:class:`sitl.session_record.OfflineSession`);
    ``show_progress``: a bar of the frames flown, on a terminal (:func:`frame_ticker`). ``on_tick(t_usec,
    estimate or None)`` is called on every publish tick; ``keep_poses=False`` keeps no per-tick pose in the record
    (ground truth, telemetry, estimates: 3 kB a tick, 0.3 GB an hour), for runs that measure the app's own memory
    (``sitl soak`` takes what it needs through ``on_tick``); ``camera``: the frames' source (default
    ``SimCamera(scenario)``; the soak's reuses the frames of its repeated laps); ``record``: the record to fill (a
    caller reads it while the flight runs, and keeps it if ``on_tick`` raises to end the flight early); ``start_s``:
    begin the flight there (at a camera frame), the telemetry streaming ``TELEMETRY_WARMUP_USEC`` (10 s) earlier (a
    fresh app meeting a flight under way: what happens at a time of a long flight without flying up to it);
    ``on_keyframe(output, verdict)`` after each keyframe the publisher took (diagnostics)."""
    t_wall = time.perf_counter()
    camera = camera if camera is not None else SimCamera(scenario)
    traj, errors = camera.trajectory, scenario.error_model()
    truth = scenario.scoring_trajectory()  # relative to the surveyed turbine the companion is given
    perception = make_perception(config.perception, config.camera, config.turbine.skeleton())
    pipeline = LocalisationPipeline.from_config(config, perception)
    publisher = EstimatePublisher(config.filter, config.health)
    session = None if session_path is None else OfflineSession(session_path, config, pipeline, scenario)

    end_usec = traj.duration_usec if duration_s is None else min(traj.duration_usec, int(duration_s * 1e6))
    frame_dt = int(1e6 / scenario.camera.fps)
    pub_dt = int(1e6 / config.output.rate_hz)
    start_usec = 0 if not start_s else min(end_usec, max(0, int(start_s * 1e6)) // frame_dt * frame_dt)
    telemetry = _OfflineTelemetry(traj, errors, config, start_usec=max(0, start_usec - TELEMETRY_WARMUP_USEC))
    rec = record if record is not None else FlightRecord()
    outputs: list[KeyframeOutput] = []
    next_pub = start_usec
    visible = 0.0
    reinit = False
    last_sent: int | None = None
    t = start_usec
    seq = start_usec // frame_dt
    tick, close_bar = frame_ticker(end_usec - start_usec, frame_dt, "fly (offline)", show_progress)
    while t <= end_usec:
        telemetry.feed(t)
        f = camera.frame_at(t)
        rec.frames += 1
        look = telemetry.intake.buffer.pose_at(t)
        tel = look.T_world_body
        out: KeyframeOutput | FrameSkipped | None = None
        t0, c0 = time.perf_counter(), time.process_time()
        if tel is not None:  # as companion run: a frame without a telemetry pose is not processed
            frame = Frame(t, seq, f.rgb, None, f.meta())
            if reinit:  # health asked for it since the last frame: before this one, as companion run does
                reinit = False
                pipeline.reinitialise(publisher.reinit_seed(t, tel))
            out = pipeline.process(frame, tel, gnss_fix_type(errors, t))
            if session is not None:
                session.frame(t, f.rgb, tel)
        if isinstance(out, FrameSkipped):
            visible = out.prior_visible_fraction
        elif out is not None and tel is not None:
            visible = pipeline.prior_visible_fraction(out.T_world_body)
            sent = publisher.filter.apply(tel) if publisher.filter.initialised else tel
            locked = publisher.status is not None and publisher.status.send_allowed
            verdict = publisher.on_keyframe(out, health_inputs(telemetry.intake, t, visible))
            if locked or rec.keyframe_refusals:
                refused, good = refused_good_correction(out, verdict.gate.accepted, sent, truth.pose_at(t))
                rec.keyframe_refusals.append((t, refused, good))
            rec.keyframes += 1
            latency_ms = (time.perf_counter() - t0) * 1e3
            rec.keyframe_latency_ms.append(latency_ms)
            rec.keyframe_cpu_ms.append((time.process_time() - c0) * 1e3)
            reinit |= _after_health(verdict.health, rec)
            if session is not None:
                session.health(verdict.health)
                session.keyframe(out, verdict.gate.outcome.value, latency_ms)
            if on_keyframe is not None:
                on_keyframe(out, verdict)
            if keep_outputs:
                outputs.append(out)
        # publish ticks until the next frame
        while next_pub < t + frame_dt and next_pub <= end_usec:
            telemetry.feed(next_pub)
            raw_p = errors.corrupt(traj.state_at(next_pub)).T_world_body if keep_poses or session else None
            status = publisher.tick(health_inputs(telemetry.intake, next_pub, visible))
            reinit |= _after_health(status, rec)
            est, lookup = tick_estimate(telemetry.intake, publisher, next_pub, last_sent, rec)
            tel_p = None if lookup is None else lookup.T_world_body
            if session is not None:
                session.health(status)
                if tel_p is not None and raw_p is not None:
                    session.tick(next_pub, raw_p, tel_p, est)
            rec.publish_ticks += 1
            sent_sample = None if est is None else PosedSample(est.time_usec, est.T_world_body, est.covariance_6x6)
            if keep_poses:
                rec.groundtruth.append(PosedSample(next_pub, traj.pose_at(next_pub)))
                rec.telemetry.append(PosedSample(next_pub, raw_p))  # type: ignore[arg-type]
                if tel_p is not None:
                    rec.telemetry_smoothed.append(PosedSample(next_pub, tel_p))
            if est is not None and sent_sample is not None:
                last_sent = est.time_usec
                rec.estimates_sent += 1
                if keep_poses:
                    rec.estimates.append(sent_sample)
                    rec.reset_counters.append(est.reset_counter)
            if on_tick is not None:
                on_tick(next_pub, sent_sample)
            next_pub += pub_dt
        t += frame_dt
        seq += 1
        tick()
    close_bar()
    rec.wall_s = time.perf_counter() - t_wall
    if session is not None:
        session.close()
    return rec, outputs


class _OfflineTelemetry:
    """The autopilot's attitude and local position streams on simulated time, into a
    :class:`~companion.app.telemetry_intake.TelemetryIntake` whose clock is that time (module docstring)."""

    def __init__(self, traj: object, errors: object, config: AppConfig, rates: StreamRates | None = None,
                 start_usec: int = 0) -> None:
        r = rates or StreamRates()
        self._traj, self._errors = traj, errors
        self._att_hz, self._pos_hz = r.attitude_quaternion_hz, r.local_position_ned_hz
        self._att_k = math.ceil(start_usec * self._att_hz / 1e6)  # the streams' first samples at or after it
        self._pos_k = math.ceil(start_usec * self._pos_hz / 1e6)
        self._now = start_usec
        self.intake = TelemetryIntake(TelemetryBuffer(), PositionSmoother(config.smoother), config.telemetry,
                                      config.output.max_telemetry_age_s, clock=lambda: self._now)

    def _state(self, t_usec: int):  # type: ignore[no-untyped-def]
        return self._errors.corrupt(self._traj.state_at(t_usec))  # type: ignore[attr-defined]

    def feed(self, until_usec: int) -> None:
        """Every sample of both streams up to ``until_usec``, in time order (each stamped with its own time, the
        autopilot's stamp the same: offline there is one clock)."""
        while True:
            t_att = int(round(self._att_k * 1e6 / self._att_hz))
            t_pos = int(round(self._pos_k * 1e6 / self._pos_hz))
            t = min(t_att, t_pos)
            if t > until_usec:
                break
            self._now = t
            s = self._state(t)
            if t_att == t:
                q = s.q_wxyz
                self.intake.on_attitude(AttitudeSample(t, (float(q[0]), float(q[1]), float(q[2]), float(q[3])), t))
                self._att_k += 1
            if t_pos == t:
                p, v = s.pos_ned_m, s.vel_ned_m_s
                self.intake.on_position(PositionSample(t, (float(p[0]), float(p[1]), float(p[2])),
                                                       (float(v[0]), float(v[1]), float(v[2])), t))
                self._pos_k += 1
        self._now = until_usec


def health_inputs(intake: TelemetryIntake, t_usec: int, visible: float) -> HealthInputs:
    """Health's inputs at ``t_usec``: the link is always heard offline; the telemetry's age as ``intake``'s buffer
    has it."""
    age = intake.telemetry_age_s(t_usec)
    return HealthInputs(t_usec, 0.0, age if math.isfinite(age) else 0.0, visible)


def tick_estimate(
    intake: TelemetryIntake, publisher: EstimatePublisher, t_usec: int, last_sent_usec: int | None, rec: FlightRecord
) -> tuple[Estimate | None, PoseLookup | None]:
    """One publish tick as ``companion run`` makes it: the intake's guard and the pose to publish, then
    ``companion run``'s own :func:`companion.app.runner.estimate_to_send` (the publisher's estimate, None when the
    guard stops it, counted in ``rec.estimates_guarded``, else with the doubt's covariance inflation added; offline
    there is one frame, never stale). Returns (the estimate to send, the telemetry lookup it was made from)."""
    decision = intake.guard(t_usec)
    lookup = intake.pose_to_publish(t_usec, last_sent_usec)
    if lookup is None or lookup.T_world_body is None:
        return None, lookup
    tick = estimate_to_send(publisher, decision, lookup.time_usec, lookup.T_world_body)
    if tick.held is not None:
        rec.estimates_guarded += 1
    return tick.estimate, lookup


def _after_health(status: HealthStatus, rec: FlightRecord) -> bool:
    """Record the health events; whether the pipeline must re-initialise."""
    for ev in status.events:
        rec.health_events.append(f"{ev.time_usec / 1e6:7.2f}s {ev.previous.name} -> {ev.state.name}: {ev.reason}")
    return status.reinitialise
