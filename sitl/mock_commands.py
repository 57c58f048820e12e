"""The mock autopilot's incoming side: commands, parameters, TIMESYNC, and the estimates it receives.

The middle layer of :class:`sitl.mock_autopilot.MockAutopilot`, split verbatim out of that module (issue 24).
"""

from __future__ import annotations

import bisect
import logging
import math
import struct
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from companion.core.frames import (
    euler_rpy_from_rotation,
    quat_wxyz_from_rotation,
    rotation_from_euler_rpy,
    rotation_from_quat_wxyz,
)
from companion.errors import ValidationError
from sitl.mavlink_records import (
    EstimateMessage,
    ReceivedEstimate,
    ReceivedStatusText,
    VehicleState,
)
from sitl.mock_streams import _MockStreams
from sitl.mock_types import (
    _frame_name,
)

logger = logging.getLogger(__name__)


class _MockCommands(_MockStreams):
    """Incoming messages of :class:`~sitl.mock_autopilot.MockAutopilot`."""

    def nav_state_at(self, time_usec: int) -> VehicleState | None:
        """The (uncorrected) state the mock sampled from ``state_fn`` nearest to ``time_usec``, if that
        is within 50 ms of a sample in the history (``nav_history_s``), else None."""
        with self._lock:
            return self._nav_state_at_locked(time_usec)

    def _nav_state_at_locked(self, time_usec: int) -> VehicleState | None:
        if not self._nav_t:
            return None
        times = self._nav_t
        i = bisect.bisect_left(times, time_usec)
        best = None
        for j in (i - 1, i):
            if 0 <= j < len(times) and (best is None or abs(times[j] - time_usec) < abs(times[best] - time_usec)):
                best = j
        assert best is not None
        if abs(times[best] - time_usec) > 50_000:
            return None
        return self._nav_s[best]


    # ---- incoming ------------------------------------------------------------------------------------
    def _handle(self, msg: Any, arrival: int) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        with self._cond:
            self._received[mtype] = self._received.get(mtype, 0) + 1
            if mtype == "HEARTBEAT":
                self._companions.add(src)
                self._companion_status[src] = int(msg.system_status)
        handler = getattr(self, f"_on_{mtype.lower()}", None)
        if handler is not None:
            handler(msg, arrival)
        with self._cond:
            self._cond.notify_all()

    def _targets_us(self, msg: Any) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.config.system_id) and tc in (0, self.config.component_id)

    def _ack(self, msg: Any, result: int) -> None:
        self._send(self._mav.command_ack_encode(msg.command, result, 0, 0, msg.get_srcSystem(),
                                                msg.get_srcComponent()))

    def _on_command_long(self, msg: Any, arrival: int) -> None:
        if not self._targets_us(msg):
            return
        m = mavlink2
        cmd = int(msg.command)
        if cmd == m.MAV_CMD_REQUEST_MESSAGE:
            self._request_message(msg, int(msg.param1), arrival)
        elif cmd == m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(msg, m.MAV_RESULT_ACCEPTED)
            self._send_autopilot_version()
        elif cmd == m.MAV_CMD_SET_MESSAGE_INTERVAL:
            self._set_interval(msg, int(msg.param1), float(msg.param2))
        elif cmd == m.MAV_CMD_GET_MESSAGE_INTERVAL:
            stream = self._streams.get(int(msg.param1))
            if stream is None:
                self._ack(msg, m.MAV_RESULT_DENIED)
                return
            self._ack(msg, m.MAV_RESULT_ACCEPTED)
            interval = int(1e6 / stream.hz) if stream.hz > 0 else -1
            self._send(self._mav.message_interval_encode(stream.msg_id, interval))
        else:
            self._ack(msg, m.MAV_RESULT_UNSUPPORTED)

    def _on_command_int(self, msg: Any, arrival: int) -> None:
        if self._targets_us(msg):
            self._ack(msg, mavlink2.MAV_RESULT_UNSUPPORTED)

    def _request_message(self, msg: Any, msg_id: int, now: int) -> None:
        m = mavlink2
        if msg_id == m.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self._ack(msg, m.MAV_RESULT_ACCEPTED)
            self._send_autopilot_version()
        elif msg_id == m.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
            if self.origin is None:  # PX4: the stream's request_message() fails while no origin is set
                self._ack(msg, m.MAV_RESULT_FAILED)
                return
            self._ack(msg, m.MAV_RESULT_ACCEPTED)
            self._send_gps_origin(now)
        elif msg_id in self._streams:
            self._ack(msg, m.MAV_RESULT_ACCEPTED)
            state = self._last_state or self._sample_state(now)
            self._streams[msg_id].send(now, state)
        else:
            self._ack(msg, m.MAV_RESULT_UNSUPPORTED)

    def _set_interval(self, msg: Any, msg_id: int, interval_us: float) -> None:
        m = mavlink2
        stream = self._streams.get(msg_id)
        if stream is None:
            self._ack(msg, m.MAV_RESULT_DENIED)
            return
        with self._lock:
            if interval_us < 0:
                stream.hz = 0.0
            elif interval_us == 0:
                stream.hz = stream.default_hz
            else:
                stream.hz = min(1000.0, 1e6 / interval_us)
            stream.next_due_usec = self._clock()
        logger.info("mock autopilot: %s now at %.1f Hz", stream.name, stream.hz)
        self._ack(msg, m.MAV_RESULT_ACCEPTED)

    def _on_timesync(self, msg: Any, arrival: int) -> None:
        now_ns = self._boot_us(arrival) * 1000
        if msg.tc1 == 0:  # a request: answer with our time
            self._send(self._mav.timesync_encode(now_ns, msg.ts1))
        else:  # an answer to one of ours
            with self._lock:
                self._timesync.update(int(msg.ts1), int(msg.tc1), now_ns)

    def _on_ping(self, msg: Any, arrival: int) -> None:
        if msg.target_system == 0 and msg.target_component == 0:
            self._send(self._mav.ping_encode(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()))

    def _param_value(self, name: str, index: int) -> Any:
        value, is_int = self._params[name]
        m = mavlink2
        if is_int:  # PX4 sends INT32 parameters byte-wise in the float field
            encoded = struct.unpack("<f", struct.pack("<i", int(value)))[0]
            ptype = m.MAV_PARAM_TYPE_INT32
        else:
            encoded, ptype = float(value), m.MAV_PARAM_TYPE_REAL32
        return self._mav.param_value_encode(name.encode(), encoded, ptype, len(self._params), index)

    def _on_param_request_list(self, msg: Any, arrival: int) -> None:
        if self._targets_us(msg):
            for i, name in enumerate(list(self._params)):
                self._send(self._param_value(name, i))

    def _param_name(self, raw: Any) -> str:
        return raw.decode(errors="replace") if isinstance(raw, bytes) else str(raw)

    def _on_param_request_read(self, msg: Any, arrival: int) -> None:
        if not self._targets_us(msg):
            return
        names = list(self._params)
        name = self._param_name(msg.param_id).rstrip("\x00")
        if msg.param_index >= 0 and msg.param_index < len(names):
            name = names[msg.param_index]
        if name in self._params:
            self._send(self._param_value(name, names.index(name)))

    def _on_param_set(self, msg: Any, arrival: int) -> None:
        if not self._targets_us(msg):
            return
        name = self._param_name(msg.param_id).rstrip("\x00")
        if name not in self._params:
            return  # PX4 ignores unknown names (the client times out)
        is_int = self._params[name][1]
        value: float = (struct.unpack("<i", struct.pack("<f", msg.param_value))[0] if is_int
                        else float(msg.param_value))
        with self._lock:
            self._params[name] = (value, is_int)
        self._send(self._param_value(name, list(self._params).index(name)))

    def _on_mission_request_list(self, msg: Any, arrival: int) -> None:
        if self._targets_us(msg):
            self._send(self._mav.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), 0,
                                                      getattr(msg, "mission_type", 0)))

    def _synced(self, time_usec: int, arrival: int) -> int:
        """PX4's ``sync_stamp``: the sender's time on our clock, or the arrival time without a sync."""
        with self._lock:
            ts = self._timesync
            if ts.converged and ts.offset_ns is not None and time_usec > 0:  # boot clock -> host clock
                return int(round((time_usec + ts.offset_ns / 1000.0) / self.config.clock_rate)) + self._boot_usec
        return arrival

    def _record(self, est: ReceivedEstimate) -> None:
        with self._cond:
            self._estimates.append(est)
            fusion = self.fusion
            nav = self._nav_state_at_locked(est.synced_time_usec)
        if fusion is not None:
            fusion.on_estimate(est, nav)

    def _on_vision_position_estimate(self, msg: Any, arrival: int) -> None:
        rpy = (float(msg.roll), float(msg.pitch), float(msg.yaw))
        try:
            q = tuple(float(x) for x in quat_wxyz_from_rotation(rotation_from_euler_rpy(*rpy)))
        except ValidationError:
            q = (math.nan,) * 4
        self._record(ReceivedEstimate(
            arrival_time_usec=arrival, message=EstimateMessage.VISION_POSITION_ESTIMATE,
            time_usec=int(msg.usec), synced_time_usec=self._synced(int(msg.usec), arrival),
            frame="MAV_FRAME_LOCAL_NED", pos_m=(float(msg.x), float(msg.y), float(msg.z)), rpy_rad=rpy,
            q_wxyz=q,  # type: ignore[arg-type]
            covariance_21=tuple(float(c) for c in msg.covariance), reset_counter=int(msg.reset_counter),
            source_system=msg.get_srcSystem(), source_component=msg.get_srcComponent()))

    def _on_odometry(self, msg: Any, arrival: int) -> None:
        q = tuple(float(x) for x in msg.q)
        try:
            rpy = tuple(float(x) for x in euler_rpy_from_rotation(rotation_from_quat_wxyz(q)))
        except ValidationError:
            rpy = (math.nan,) * 3
        self._record(ReceivedEstimate(
            arrival_time_usec=arrival, message=EstimateMessage.ODOMETRY,
            time_usec=int(msg.time_usec), synced_time_usec=self._synced(int(msg.time_usec), arrival),
            frame=_frame_name(int(msg.frame_id)), child_frame=_frame_name(int(msg.child_frame_id)),
            pos_m=(float(msg.x), float(msg.y), float(msg.z)),
            rpy_rad=rpy, q_wxyz=q,  # type: ignore[arg-type]
            covariance_21=tuple(float(c) for c in msg.pose_covariance),
            reset_counter=int(msg.reset_counter), source_system=msg.get_srcSystem(),
            source_component=msg.get_srcComponent(),
            vel_m_s=(float(msg.vx), float(msg.vy), float(msg.vz)),
            ang_vel_rad_s=(float(msg.rollspeed), float(msg.pitchspeed), float(msg.yawspeed)),
            velocity_covariance_21=tuple(float(c) for c in msg.velocity_covariance),
            quality_percent=int(msg.quality), estimator_type=int(msg.estimator_type)))

    def _on_statustext(self, msg: Any, arrival: int) -> None:
        raw = msg.text
        text = raw.decode(errors="replace") if isinstance(raw, bytes) else str(raw)
        text = text.split("\x00", 1)[0]
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        msg_id = int(getattr(msg, "id", 0))
        if msg_id != 0:  # chunked: collect until a chunk shorter than the 50-char field
            key = (src[0], src[1], msg_id)
            parts = self._chunks.setdefault(key, [])
            parts.append(text)
            if len(text) >= 50:
                return
            text = "".join(self._chunks.pop(key))
        with self._cond:
            self._status_texts.append(ReceivedStatusText(arrival, int(msg.severity), text, src[0], src[1]))

