"""The autopilot link: MAVSDK (4.x native binding, ``mavsdk.asyncio``) in, typed records out, and back.

``MavsdkLink`` connects as a MAVLink *companion computer* component (MAVSDK's
``ComponentType.COMPANION_COMPUTER``: system id 1, component id 195), waits for the autopilot, and
offers:

- one async generator per telemetry stream (:meth:`attitude`, :meth:`position`, :meth:`gps`,
  :meth:`gps_info`, :meth:`imu`, :meth:`home`, :meth:`flight_state`, :meth:`connection`), yielding the
  frozen records of :mod:`companion.io.telemetry`; each subscribes on first ``anext`` and unsubscribes
  in ``finally`` (closing the generator, breaking out of ``async for``, cancelling the task or
  :meth:`close` all end it);
- :meth:`send_vision_position_estimate` and :meth:`send_odometry` through MAVSDK's mocap plugin
  (``MocapAsync.set_vision_position_estimate`` / ``set_odometry``), refusing NaN/inf with
  ``ValidationError`` *before* anything is sent;
- :meth:`send_status_text` through the ``server_utility`` plugin (``ServerUtilityAsync.send_status_text``:
  MAVSDK offers it to a companion; it sends STATUSTEXT from our component and splits text over 50
  characters into MAVLink 2 chunks, ``id``/``chunk_seq``);
- :meth:`set_rates`: ``Telemetry.set_rate_*`` (MAV_CMD_SET_MESSAGE_INTERVAL) for the streams we use.

Time stamps: see :mod:`companion.io.telemetry`. Arrival times are taken in MAVSDK's callback thread
(not when the asyncio loop gets round to the record), so a busy loop does not skew them. Outgoing
``time_usec`` arguments are the companion's monotonic clock (µs).

Outgoing stamps and TIMESYNC (issue 25): the link runs TIMESYNC itself (``LinkConfig.timesync``), not
MAVSDK. MAVSDK's exchange (``System.enable_timesync()``) estimates an offset only, once every 5 s, and
answers the autopilot's requests on that shifted clock: with the autopilot's clock 5 % slow (a lockstep
simulator's real-time factor) its stamps drifted up to 250 ms between exchanges, and PX4's ``sync_stamp``
saw the estimates -48..+237 ms old. Instead one :class:`~companion.io.clock.ClockMapper` learns the
autopilot clock's offset and rate from the bound autopilot's TIMESYNC messages (its requests carry its time
in ``ts1``, its answers to ours in ``tc1``; the link asks once per HEARTBEAT), the link answers the
autopilot's requests with ``to_remote(now)`` and stamps every estimate with ``to_remote(time_usec)``: the
autopilot's TIMESYNC filter sees a clock running at its own rate (offset constant), and the stamps and the
answers share one clock, so ``sync_stamp`` gives the capture time back within the mapping's jitter. The
stamp goes through MAVSDK's mocap plugin, whose ``time_in`` adds MAVSDK's own offset, which stays 0 while
MAVSDK's TIMESYNC is off (``AutopilotTime::time_in``), so the field carries the stamp as made. The link
answers only once the mapper's points span a second (its rate measured): until then the autopilot is not
synced and stamps estimates on arrival (PX4 and the mock alike), as it did for up to 5 s with MAVSDK's
exchange; before the autopilot's first TIMESYNC message the stamp is the companion's own clock. A TIMESYNC
answer from any other component never enters the mapping (it is still reported: ``LinkTrust.timesync_suspect``).

Streams are async generators: end them deterministically with ``contextlib.aclosing`` (or by
cancelling the task that iterates them). Merely breaking out of ``async for`` leaves the MAVSDK
subscription alive until the generator is garbage-collected and the loop finalises it.

Frames: VISION_POSITION_ESTIMATE is read by PX4 as local NED (the default, and what this app sends).
MAVSDK's ``Odometry.MavFrame`` offers only MOCAP_NED (MAVLink frame 14, deprecated) and LOCAL_FRD (20);
PX4's ODOMETRY handler (v1.14+) accepts LOCAL_NED/ENU/FRD/FLU and silently ignores the position in
frame 14, so ODOMETRY goes out as ``OdometryFrame.LOCAL_NED`` (written MOCAP_NED by MAVSDK, relabelled by
the gate) or LOCAL_FRD (EKF2 then treats it as an FRD frame of arbitrary heading and aligns it itself).

Whom the telemetry comes from (issue 20): MAVSDK's Telemetry plugin merges every component of the
autopilot's system id, so any component claiming system 1 (a rogue 1/99) fed its attitude and position
straight into the estimate. The streams the estimate is built from (:meth:`attitude`, :meth:`position`,
:meth:`imu`, :meth:`gps`, :meth:`gps_info`, :meth:`home`, :meth:`origin`) therefore come through MAVSDK's
``mavlink_direct`` plugin, which hands over each raw message with its system and component id, and only
messages from **the bound autopilot component** are converted. At :meth:`connect` the link binds to the
first HEARTBEAT of the autopilot's system whose ``type`` is a vehicle's ``MAV_TYPE`` and whose
``autopilot`` is ``MAV_AUTOPILOT_PX4`` or ``MAV_AUTOPILOT_ARDUPILOTMEGA``, from component
``LinkConfig.autopilot_component_id`` (1, ``MAV_COMP_ID_AUTOPILOT1``, which PX4's ``MAV_COMP_ID`` and
ArduPilot default to; 0: any component), of system ``LinkConfig.autopilot_system_id`` (0: the first
autopilot MAVSDK discovers). Everything else is ignored and counted (:meth:`trust`, one log line per
sender and message). What cannot be separated is watched instead: MAVSDK's TIMESYNC handler accepts an
answer from any component of the system and then shifts every outgoing ``time_usec`` by what the
stranger claimed, so a TIMESYNC answer from another component marks the time base suspect
(``LinkTrust.timesync_suspect``) until the autopilot's own next answer (MAVSDK asks every 5 s) has reset
it; the app does not send meanwhile. A second component whose HEARTBEAT claims to be an autopilot is
reported (``LinkTrust.rogue_autopilots``). :meth:`flight_state` (armed, in air, flight mode: used for the
log only) and :meth:`connection` still come from MAVSDK's merged view.

Liveness: ``LinkTrust.last_heard_usec`` is the arrival of the newest message of any kind from the bound
autopilot, so the app judges the link by the telemetry that actually arrives, not only by MAVSDK's
heartbeat timer (random datagrams on the port once made MAVSDK miss 3 s of heartbeats while 50 Hz
telemetry kept arriving).

Why the subscriptions stamp in MAVSDK's callback (the synchronous plugins, on the asyncio ``System``'s
underlying system, exactly as the ``...Async`` plugins do internally) instead of ``TelemetryAsync``'s
generators: those enqueue without bound and carry no arrival time. Ours stamp in the callback and keep
at most ``queue_size`` records per subscription (dropping the oldest, counted in :attr:`MavsdkLink.dropped`).
"""

from __future__ import annotations

import asyncio
import logging
import math
import time

import numpy as np
from numpy.typing import ArrayLike

from companion.errors import LinkError, ValidationError, require_finite
from companion.io.link_streams import _LinkStreams
from companion.io.link_types import (
    _CLOSED,
    AUTOPILOT_TYPES,
    STATUS_TEXT_MAX_CHARS,
    URL_SCHEMES,
    VEHICLE_TYPES,
    LinkConfig,
    LinkTrust,
    OdometryFrame,
    StatusSeverity,
    TelemetryRates,
    _time,
    _vec3,
    claims_autopilot,
    covariance_21,
    pose_covariance_from_sigmas,
    route_mavsdk_log,
    validate_url,
)
from companion.io.mavlink_gate import UdpGate, binds_all_interfaces, gate_applies

__all__ = [
    "AUTOPILOT_TYPES",
    "LinkConfig",
    "LinkTrust",
    "OdometryFrame",
    "STATUS_TEXT_MAX_CHARS",
    "StatusSeverity",
    "TelemetryRates",
    "URL_SCHEMES",
    "VEHICLE_TYPES",
    "claims_autopilot",
    "covariance_21",
    "pose_covariance_from_sigmas",
    "route_mavsdk_log",
    "validate_url",
    "MavsdkLink",
]

logger = logging.getLogger(__name__)


# ---- the link ---------------------------------------------------------------------------------
class MavsdkLink(_LinkStreams):
    """One MAVSDK instance talking to one autopilot. ``async with MavsdkLink(cfg) as link: ...``."""

    # ---- lifecycle -----------------------------------------------------------------------------
    async def connect(self) -> None:
        """Open the connection and wait for an autopilot; LinkError if none within the timeout."""
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, MavsdkConnectionError
        from mavsdk.asyncio.plugins.server_utility import ServerUtilityAsync
        from mavsdk.plugins.mavlink_direct import MavlinkDirect
        from mavsdk.plugins.mocap import Mocap
        from mavsdk.plugins.telemetry import Telemetry

        cfg = self.config
        if self._mavsdk is not None:
            return
        if cfg.route_mavsdk_log:
            route_mavsdk_log()
        self._mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
        try:
            if binds_all_interfaces(cfg.url):
                logger.warning("%s listens on every network interface: anyone on those networks can talk to the "
                               "link (use 127.0.0.1, the autopilot's interface address, udpout or serial)", cfg.url)
            try:
                if gate_applies(cfg.url, cfg.gate):  # MAVSDK's UDP sends to every peer: our socket, see the gate
                    await self._mavsdk.add_any_connection("raw://")
                    self.gate = UdpGate(cfg.url, cfg.gate, self._mavsdk._mavsdk, cfg.autopilot_system_id,
                                        cfg.autopilot_component_id)
                    self.gate.start()
                else:
                    await self._mavsdk.add_any_connection(cfg.url)
            except MavsdkConnectionError as exc:
                raise LinkError(f"cannot open {cfg.url}: {exc}") from exc
            deadline = time.monotonic() + cfg.connect_timeout_s
            system = await self._find_system(deadline)
            if system is None:
                raise LinkError(f"no autopilot heard on {cfg.url} within {cfg.connect_timeout_s:g} s")
            self._system = system
            sysid = await system.get_system_id()
            self._direct = MavlinkDirect(system._system)
            self._watch_handles = [self._direct.subscribe_message("HEARTBEAT", self._on_heartbeat),
                                   self._direct.subscribe_message("TIMESYNC", self._on_timesync)]
            bound = await asyncio.to_thread(self._bound_event.wait, max(0.0, deadline - time.monotonic()))
            if not bound:
                comp = cfg.autopilot_component_id or "any"
                raise LinkError(f"system {sysid} on {cfg.url}: no HEARTBEAT of a PX4/ArduPilot vehicle autopilot "
                                f"from component {comp} within {cfg.connect_timeout_s:g} s "
                                "([connection] autopilot_component_id)")
            self._telemetry = Telemetry(system._system)  # see the module docstring
            self._mocap = Mocap(system._system)  # synchronous: see send_vision_position_estimate
            self._server_utility = ServerUtilityAsync(system)
            logger.info("autopilot %d/%d connected on %s; telemetry from other components is ignored",
                        *(self._bound or (sysid, 0)), cfg.url)
            # TIMESYNC: the link's own (_on_timesync, _on_heartbeat), not MAVSDK's enable_timesync()
            if cfg.set_rates_on_connect:
                await self.set_rates(cfg.rates)
        except BaseException:
            await self.close()
            raise

    async def close(self) -> None:
        """End every open subscription, release the plugins and the MAVSDK instance. Idempotent."""
        for q in list(self._queues):
            self._offer(q, _CLOSED, "")
        # Plugins first: they hold references into the MAVSDK instance (mavsdk destroys them too,
        # via the system, but explicit is cheaper than relying on the weak sets).
        for plugin in (self._telemetry, self._mocap, self._server_utility, self._direct):
            if plugin is not None:
                plugin.destroy()  # MavlinkDirect.destroy also ends its subscriptions
        self._telemetry = self._mocap = self._server_utility = self._direct = None
        self._watch_handles = []
        self._system = None
        if self.gate is not None:
            gate, self.gate = self.gate, None
            await asyncio.get_running_loop().run_in_executor(None, gate.close)
        if self._mavsdk is not None:
            mavsdk, self._mavsdk = self._mavsdk, None
            await asyncio.get_running_loop().run_in_executor(None, mavsdk.destroy)

    async def __aenter__(self) -> MavsdkLink:
        await self.connect()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # ---- sending -------------------------------------------------------------------------------
    async def send_vision_position_estimate(
        self,
        time_usec: int,
        pos_ned_m: ArrayLike,
        rpy_rad: ArrayLike,
        covariance: ArrayLike | None = None,
        reset_counter: int = 0,
    ) -> None:
        """VISION_POSITION_ESTIMATE: local NED position (m), roll/pitch/yaw (rad) of body FRD in NED.

        ``time_usec`` is our clock at the pose's validity (the frame capture time), so the autopilot
        can compensate the delay (PX4 maps it through TIMESYNC). ``covariance``: (21,) upper triangle
        of the 6x6 (x, y, z, roll, pitch, yaw) or the 6x6 itself; None sends MAVLink's "unknown"
        (single NaN). ``reset_counter`` is sent modulo 256 (the MAVLink field is uint8).
        """
        from mavsdk.plugins.mocap import AngleBody, Covariance, MocapError, PositionBody, VisionPositionEstimate

        t = _time("vision estimate time_usec", time_usec)
        p = _vec3("vision estimate pos_ned_m", pos_ned_m)
        r = _vec3("vision estimate rpy_rad", rpy_rad)
        cov = covariance_21("vision estimate covariance", covariance)
        if self._mocap is None:
            raise LinkError("autopilot link is not connected")
        msg = VisionPositionEstimate(self._outgoing_usec(t), PositionBody(*p), AngleBody(*r), Covariance(cov),
                                     int(reset_counter) % 256)
        # Called on the event loop, not through an executor as ``MocapAsync`` does: the C call only packs the
        # message and queues it for MAVSDK's own sender thread (the gate's ``_send_from_mavsdk`` runs there), and
        # ctypes releases the GIL meanwhile. The executor hop cost a thread wake-up, two GIL hand-overs and a
        # loop wake-up per estimate at 30 Hz, beside the keyframe (results/latency/README.md).
        try:
            self._mocap.set_vision_position_estimate(msg)
        except MocapError as exc:
            raise LinkError(f"VISION_POSITION_ESTIMATE not sent: {exc.result.name}") from exc

    async def send_odometry(
        self,
        time_usec: int,
        pos_m: ArrayLike,
        q_wxyz: ArrayLike,
        *,
        frame: OdometryFrame = OdometryFrame.LOCAL_NED,
        vel_body_m_s: ArrayLike | None = None,
        ang_vel_body_rad_s: ArrayLike | None = None,
        pose_covariance: ArrayLike | None = None,
        velocity_covariance: ArrayLike | None = None,
        reset_counter: int = 0,
        quality_percent: int = 0,
    ) -> None:
        """ODOMETRY (estimator type VISION): pose of body FRD in ``frame``; child frame BODY_FRD.

        Velocities are in the body frame; None sends NaN (unknown, PX4 then fuses no velocity).
        ``quality_percent``: -1 failed, 0 unknown, 1..100 worst..best (MAVLink semantics).
        """
        from mavsdk.plugins.mocap import (
            AngularVelocityBody,
            Covariance,
            MocapError,
            Odometry,
            PositionBody,
            Quaternion,
            SpeedBody,
        )

        t = _time("odometry time_usec", time_usec)
        p = _vec3("odometry pos_m", pos_m)
        q = np.asarray(q_wxyz, dtype=np.float64).reshape(-1)
        if q.shape != (4,):
            raise ValidationError(f"odometry q_wxyz must have 4 elements, got shape {q.shape}")
        require_finite("odometry q_wxyz", q)
        n = float(np.linalg.norm(q))
        if not 0.9 < n < 1.1:
            raise ValidationError(f"odometry q_wxyz must be a unit quaternion, got norm {n:.3f}")
        q = q / n
        v = _vec3("odometry vel_body_m_s", vel_body_m_s) if vel_body_m_s is not None else (math.nan,) * 3
        w = (_vec3("odometry ang_vel_body_rad_s", ang_vel_body_rad_s) if ang_vel_body_rad_s is not None
             else (math.nan,) * 3)
        pc = covariance_21("odometry pose_covariance", pose_covariance)
        vc = covariance_21("odometry velocity_covariance", velocity_covariance)
        if not -1 <= int(quality_percent) <= 100:
            raise ValidationError(f"odometry quality_percent must be within -1..100, got {quality_percent}")
        if self._mocap is None:
            raise LinkError("autopilot link is not connected")
        if frame is OdometryFrame.LOCAL_NED and self.gate is None:
            raise LinkError(f"ODOMETRY in MAV_FRAME_LOCAL_NED needs the MAVLink gate (a udp, tcp or serial url), not "
                            f"{self.config.url}: send VISION_POSITION_ESTIMATE or odometry_frame = local_frd")
        if self.gate is not None and frame is not OdometryFrame.LOCAL_FRD:
            self.gate.expect_odometry(frame is OdometryFrame.LOCAL_NED)
        msg = Odometry(
            time_usec=self._outgoing_usec(t),
            frame_id=Odometry.MavFrame["MOCAP_NED" if frame is OdometryFrame.LOCAL_NED else frame.value],
            position_body=PositionBody(*p), q=Quaternion(*(float(x) for x in q)), speed_body=SpeedBody(*v),
            angular_velocity_body=AngularVelocityBody(*w), pose_covariance=Covariance(pc),
            velocity_covariance=Covariance(vc), reset_counter=int(reset_counter) % 256,
            estimator_type=Odometry.MavEstimatorType.VISION, quality_percent=int(quality_percent))
        try:
            self._mocap.set_odometry(msg)  # on the loop, as the vision estimate (see there)
        except MocapError as exc:
            raise LinkError(f"ODOMETRY not sent: {exc.result.name}") from exc

    async def send_status_text(self, severity: StatusSeverity, text: str) -> None:
        """STATUSTEXT to the autopilot/ground station (MAVSDK's server_utility plugin).

        Whitespace is collapsed; MAVSDK chunks text over 50 characters; more than
        :data:`STATUS_TEXT_MAX_CHARS` is cut (with a log line).
        """
        from mavsdk.plugins.server_utility import ServerUtilityError, StatusTextType

        if self._server_utility is None:
            raise LinkError("autopilot link is not connected")
        sev = StatusSeverity(severity)
        clean = " ".join(str(text).split())
        if len(clean) > STATUS_TEXT_MAX_CHARS:
            logger.info("status text cut to %d characters: %r", STATUS_TEXT_MAX_CHARS, clean)
            clean = clean[:STATUS_TEXT_MAX_CHARS]
        if not clean:
            raise ValidationError("status text is empty")
        try:
            await self._server_utility.send_status_text(StatusTextType[sev.name], clean)
        except ServerUtilityError as exc:
            raise LinkError(f"STATUSTEXT not sent: {exc.result.name}") from exc
