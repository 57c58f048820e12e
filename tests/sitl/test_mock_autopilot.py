"""The PX4-like mock autopilot seen from a raw pymavlink companion, and the emulated EV fusion."""

from __future__ import annotations

import math
import socket
import struct
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from companion.core.frames import (
    GeodeticPoint,
    euler_rpy_from_rotation,
    ned_to_geodetic,
    quat_wxyz_from_rotation,
    rotation_from_euler_rpy,
    rotation_from_quat_wxyz,
)
from companion.errors import ValidationError
from sitl.ekf_fusion import FusionConfig, VisionFusion
from sitl.mock_autopilot import (
    EstimateMessage,
    MockAutopilot,
    MockAutopilotConfig,
    Px4FlightMode,
    StateFn,
    VehicleState,
    circle_state,
    constant_state,
    free_udp_port,
    monotonic_usec,
)

HOME = GeodeticPoint(47.3977419, 8.5455938, 488.0)


class Companion:
    """A bare MAVLink peer listening where MAVSDK's ``udpin://`` would (sysid 1, compid 195)."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.05)
        self.peer: tuple[str, int] | None = None
        self.mav = mavlink2.MAVLink(self, srcSystem=1, srcComponent=195)
        self.mav.robust_parsing = True
        self.log: list[tuple[int, Any]] = []

    def write(self, buf: bytes) -> None:  # pymavlink's file interface
        assert self.peer is not None, "no packet from the autopilot yet"
        self.sock.sendto(buf, self.peer)

    def pump(self, until: Callable[[Any], bool] | None = None, timeout_s: float = 2.0) -> Any:
        """Read for ``timeout_s`` (or until a message satisfies ``until``, which is returned)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                data, addr = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            self.peer = addr
            arrival = monotonic_usec()
            for msg in self.mav.parse_buffer(data) or []:
                if msg.get_type() == "BAD_DATA":
                    continue
                self.log.append((arrival, msg))
                if until is not None and until(msg):
                    return msg
        return None

    def of(self, mtype: str) -> list[tuple[int, Any]]:
        return [(t, m) for t, m in self.log if m.get_type() == mtype]

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def link_port() -> int:
    return free_udp_port()


@pytest.fixture
def companion(link_port: int) -> Iterator[Companion]:
    c = Companion(link_port)
    yield c
    c.close()


def start_mock(port: int, state_fn: StateFn, **kw: Any) -> MockAutopilot:
    fusion = kw.pop("fusion", None)
    return MockAutopilot(state_fn, MockAutopilotConfig(port=port, home=HOME, **kw), fusion=fusion).start()


def hover(pos: tuple[float, float, float] = (10.0, 20.0, -30.0), yaw_deg: float = 30.0) -> VehicleState:
    return VehicleState.hover(pos, math.radians(yaw_deg))


def test_streams_identify_as_px4_and_report_the_state(companion: Companion, link_port: int) -> None:
    fn = circle_state((0.0, 0.0, -25.0), radius_m=8.0, period_s=30.0, t0_usec=0)
    with start_mock(link_port, fn) as ap:
        companion.pump(timeout_s=1.3)
    assert ap.error is None
    types = {m.get_type() for _, m in companion.log}
    expected = {"HEARTBEAT", "ATTITUDE_QUATERNION", "ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT",
                "GPS_RAW_INT", "HIGHRES_IMU", "HOME_POSITION", "EXTENDED_SYS_STATE", "SYSTEM_TIME", "TIMESYNC",
                "SYS_STATUS"}
    assert expected <= types
    rates = {k: len(companion.of(k)) / 1.3 for k in sorted(expected)}
    print("received rates over 1.3 s [Hz]:", {k: round(v, 1) for k, v in rates.items()})

    _, hb = companion.of("HEARTBEAT")[0]
    assert (hb.autopilot, hb.type) == (mavlink2.MAV_AUTOPILOT_PX4, mavlink2.MAV_TYPE_QUADROTOR)
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    assert hb.custom_mode == Px4FlightMode.MISSION.custom_mode == (4 << 16) | (4 << 24)
    assert hb.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED

    boot_ms = [m.time_boot_ms for _, m in companion.of("ATTITUDE_QUATERNION")]
    assert boot_ms == sorted(boot_ms) and boot_ms[-1] < 5_000  # time since the mock's boot
    for t, m in companion.of("LOCAL_POSITION_NED")[-5:]:
        truth = fn(t)
        assert np.linalg.norm([m.x - truth.pos_ned_m[0], m.y - truth.pos_ned_m[1], m.z - truth.pos_ned_m[2]]) < 0.1
    for t, m in companion.of("ATTITUDE_QUATERNION")[-5:]:
        yaw = euler_rpy_from_rotation(rotation_from_quat_wxyz([m.q1, m.q2, m.q3, m.q4]))[2]
        yaw_truth = euler_rpy_from_rotation(rotation_from_quat_wxyz(fn(t).q_wxyz))[2]
        assert abs(math.remainder(yaw - yaw_truth, 2 * math.pi)) < math.radians(1.0)
    t, g = companion.of("GLOBAL_POSITION_INT")[-1]
    geo = ned_to_geodetic(fn(t).pos_ned_m, HOME)
    assert (g.lat * 1e-7, g.lon * 1e-7) == pytest.approx((geo.lat_deg, geo.lon_deg), abs=2e-6)
    assert g.relative_alt == pytest.approx(25_000, abs=1)
    _, h = companion.of("HOME_POSITION")[0]
    assert (h.latitude, h.longitude, h.altitude) == (473977419, 85455938, 488000)
    _, ext = companion.of("EXTENDED_SYS_STATE")[0]
    assert ext.landed_state == mavlink2.MAV_LANDED_STATE_IN_AIR
    _, imu = companion.of("HIGHRES_IMU")[0]
    assert imu.zacc == pytest.approx(-9.80665, abs=1e-4) and imu.zgyro == pytest.approx(2 * math.pi / 30, abs=1e-5)
    _, gps = companion.of("GPS_RAW_INT")[0]
    assert gps.fix_type == mavlink2.GPS_FIX_TYPE_3D_FIX and gps.satellites_visible > 6


def test_answers_the_commands_mavsdk_sends(companion: Companion, link_port: int) -> None:
    def ack_for(cmd: int) -> Callable[[Any], bool]:
        return lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd

    with start_mock(link_port, constant_state(hover())) as ap:
        companion.pump(lambda m: m.get_type() == "HEARTBEAT")
        mav = companion.mav
        mav.send(mav.command_long_encode(1, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0,
                                         mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0))
        ack = companion.pump(ack_for(mavlink2.MAV_CMD_REQUEST_MESSAGE))
        assert ack is not None and ack.result == mavlink2.MAV_RESULT_ACCEPTED
        assert (ack.target_system, ack.target_component) == (1, 195)
        ver = companion.pump(lambda m: m.get_type() == "AUTOPILOT_VERSION")
        assert ver is not None and ver.capabilities & mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2

        mav.send(mav.command_long_encode(1, 1, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                         mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 100_000, 0, 0, 0, 0, 0))
        ack = companion.pump(ack_for(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL))
        assert ack is not None and ack.result == mavlink2.MAV_RESULT_ACCEPTED
        assert ap.stream_rates_hz()["LOCAL_POSITION_NED"] == pytest.approx(10.0)
        mav.send(mav.command_long_encode(1, 1, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                         mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU, -1, 0, 0, 0, 0, 0))
        companion.pump(ack_for(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL))
        assert ap.stream_rates_hz()["HIGHRES_IMU"] == 0.0

        mav.send(mav.command_long_encode(1, 1, mavlink2.MAV_CMD_GET_MESSAGE_INTERVAL, 0,
                                         mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 0, 0, 0, 0, 0, 0))
        interval = companion.pump(lambda m: m.get_type() == "MESSAGE_INTERVAL")
        assert interval is not None and interval.interval_us == 100_000

        mav.send(mav.command_long_encode(1, 1, mavlink2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 10))
        ack = companion.pump(ack_for(mavlink2.MAV_CMD_NAV_TAKEOFF))
        assert ack is not None and ack.result == mavlink2.MAV_RESULT_UNSUPPORTED

        mav.send(mav.command_long_encode(1, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0,
                                         mavlink2.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0))
        assert companion.pump(lambda m: m.get_type() == "HOME_POSITION") is not None

        mav.send(mav.mission_request_list_encode(1, 1, 0))
        count = companion.pump(lambda m: m.get_type() == "MISSION_COUNT")
        assert count is not None and count.count == 0
    assert ap.error is None


def test_params_are_px4_style(companion: Companion, link_port: int) -> None:
    with start_mock(link_port, constant_state(hover())) as ap:
        companion.pump(lambda m: m.get_type() == "HEARTBEAT")
        mav = companion.mav
        mav.send(mav.param_request_read_encode(1, 1, b"EKF2_EV_CTRL", -1))
        pv = companion.pump(lambda m: m.get_type() == "PARAM_VALUE")
        assert pv is not None and pv.param_type == mavlink2.MAV_PARAM_TYPE_INT32
        assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 15  # byte-wise, as PX4
        mav.send(mav.param_set_encode(1, 1, b"EKF2_EVP_NOISE", 0.2, mavlink2.MAV_PARAM_TYPE_REAL32))
        echo = companion.pump(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "EKF2_EVP_NOISE")
        assert echo is not None and echo.param_value == pytest.approx(0.2)
        assert ap.param("EKF2_EVP_NOISE") == pytest.approx(0.2)
        companion.log.clear()
        mav.send(mav.param_request_list_encode(1, 1))
        companion.pump(timeout_s=0.5)
        names = {m.param_id for _, m in companion.of("PARAM_VALUE")}
        assert "EKF2_EV_DELAY" in names and len(names) == len(ap.config.params)


def test_timesync_both_ways(companion: Companion, link_port: int) -> None:
    with start_mock(link_port, constant_state(hover())) as ap:
        companion.pump(lambda m: m.get_type() == "HEARTBEAT")
        mav = companion.mav
        mav.send(mav.timesync_encode(0, 123_456_789))
        reply = companion.pump(lambda m: m.get_type() == "TIMESYNC" and m.tc1 != 0)
        assert reply is not None and reply.ts1 == 123_456_789
        # answer the mock's own TIMESYNC requests with our clock, as MAVSDK does once timesync is on
        deadline = time.monotonic() + 3.0
        while ap.timesync_offset_usec is None and time.monotonic() < deadline:
            req = companion.pump(lambda m: m.get_type() == "TIMESYNC" and m.tc1 == 0, timeout_s=0.5)
            if req is not None:
                mav.send(mav.timesync_encode(time.monotonic_ns(), req.ts1))
        offset = ap.timesync_offset_usec
        assert offset is not None
        assert offset == pytest.approx(-ap._boot_usec, abs=3_000)  # mock boot clock - our clock
        # an estimate stamped with our clock is then mapped onto the mock's clock
        t = monotonic_usec() - 25_000
        mav.send(mav.vision_position_estimate_encode(t, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0, [math.nan] + [0.0] * 20, 0))
        assert ap.wait_for(lambda a: len(a.estimates()) == 1, 2.0)
        est = ap.estimates()[0]
        assert abs(est.synced_time_usec - t) < 3_000
        assert est.arrival_time_usec - est.synced_time_usec >= 20_000


def test_records_estimates_and_chunked_status_text(companion: Companion, link_port: int) -> None:
    no_timesync = replace(MockAutopilotConfig().rates, timesync_hz=0)
    with start_mock(link_port, constant_state(hover()), rates=no_timesync) as ap:
        companion.pump(lambda m: m.get_type() == "HEARTBEAT")
        mav = companion.mav
        cov = [0.01 * (i + 1) for i in range(21)]
        mav.send(mav.vision_position_estimate_encode(42, 1.5, -2.5, -30.0, 0.1, -0.2, 2.5, cov, 7))
        q = quat_wxyz_from_rotation(rotation_from_euler_rpy(0.0, 0.0, 1.0))
        mav.send(mav.odometry_encode(43, mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_BODY_FRD, 1.0, 2.0, 3.0,
                                     list(q), 0.5, 0.0, 0.0, 0.0, 0.0, 0.1, [math.nan] + [0.0] * 20,
                                     [math.nan] + [0.0] * 20, 2, mavlink2.MAV_ESTIMATOR_TYPE_VISION, 90))
        text = "a" * 50 + "b" * 50 + "tail"
        for seq in range(3):
            chunk = text[seq * 50:(seq + 1) * 50].encode()
            mav.send(mav.statustext_encode(mavlink2.MAV_SEVERITY_NOTICE, chunk, 9, seq))
        mav.send(mav.statustext_encode(mavlink2.MAV_SEVERITY_ERROR, b"short one", 0, 0))
        assert ap.wait_for(lambda a: len(a.estimates()) == 2 and len(a.status_texts()) == 2, 2.0)
    vpe, odo = ap.estimates()
    assert vpe.message is EstimateMessage.VISION_POSITION_ESTIMATE
    assert vpe.time_usec == 42 and vpe.synced_time_usec == vpe.arrival_time_usec  # no timesync: arrival time
    assert vpe.pos_m == pytest.approx((1.5, -2.5, -30.0)) and vpe.rpy_rad == pytest.approx((0.1, -0.2, 2.5))
    assert vpe.covariance_21 == pytest.approx(cov) and vpe.reset_counter == 7
    C = vpe.covariance_6x6()
    assert C is not None and np.allclose(C, C.T) and C[0, 1] == pytest.approx(0.02)
    R = rotation_from_euler_rpy(0.1, -0.2, 2.5)
    assert np.allclose(rotation_from_quat_wxyz(vpe.q_wxyz), R, atol=1e-6)
    assert odo.message is EstimateMessage.ODOMETRY and odo.frame == "MAV_FRAME_LOCAL_NED"
    assert odo.rpy_rad[2] == pytest.approx(1.0, abs=1e-6) and odo.quality_percent == 90
    assert odo.ang_vel_rad_s == pytest.approx((0.0, 0.0, 0.1)) and not odo.covariance_known
    long, short = ap.status_texts()
    assert (long.severity, long.text) == (mavlink2.MAV_SEVERITY_NOTICE, text)
    assert (short.severity, short.text) == (mavlink2.MAV_SEVERITY_ERROR, "short one")


def test_state_fn_errors_stop_the_mock_and_are_kept(link_port: int) -> None:
    calls = {"n": 0}

    def fn(t: int) -> VehicleState:
        calls["n"] += 1
        if calls["n"] > 3:
            raise RuntimeError("flight model diverged")
        return hover()

    ap = start_mock(link_port, fn)
    try:
        assert ap.wait_for(lambda a: not a.running, 3.0)
    finally:
        ap.stop()
    assert isinstance(ap.error, RuntimeError) and "diverged" in str(ap.error)


def test_state_fn_may_return_any_object_with_the_fields(companion: Companion, link_port: int) -> None:
    from types import SimpleNamespace

    other = SimpleNamespace(time_usec=0, pos_ned_m=np.array([1.0, 2.0, -3.0]), vel_ned_m_s=np.zeros(3),
                            q_wxyz=np.array([1.0, 0.0, 0.0, 0.0]), ang_vel_frd_rad_s=np.zeros(3),
                            accel_frd_m_s2=np.array([0.0, 0.0, -9.81]), armed=True, in_air=False)
    with start_mock(link_port, lambda t: other) as ap:
        pos = companion.pump(lambda m: m.get_type() == "LOCAL_POSITION_NED")
        hb = companion.pump(lambda m: m.get_type() == "HEARTBEAT")
    assert ap.error is None and pos is not None and (pos.x, pos.y, pos.z) == (1.0, 2.0, -3.0)
    assert hb is not None and hb.custom_mode == Px4FlightMode.POSCTL.custom_mode
    with pytest.raises(ValidationError, match="accel_frd_m_s2"):
        VehicleState.coerce(SimpleNamespace(pos_ned_m=np.zeros(3), vel_ned_m_s=np.zeros(3), q_wxyz=[1, 0, 0, 0],
                                            ang_vel_frd_rad_s=np.zeros(3)))


def test_vehicle_state_validates() -> None:
    with pytest.raises(ValidationError, match="pos_ned_m"):
        VehicleState((0.0, math.nan, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))
    with pytest.raises(ValidationError, match="q_wxyz"):
        VehicleState((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0))
    s = VehicleState((0.0, 0.0, 0.0), [0.0, 0.0, 0.0], (-2.0, 0.0, 0.0, 0.0))
    assert s.q_wxyz.tolist() == [1.0, 0.0, 0.0, 0.0] and not s.pos_ned_m.flags.writeable


# ---- emulated fusion -----------------------------------------------------------------------------
# (the fusion itself: tests/sitl/test_ekf_fusion.py; here what the mock sends with it)
def test_closed_loop_telemetry_converges_to_vision(companion: Companion, link_port: int) -> None:
    """Profile C: the mock's LOCAL_POSITION_NED follows vision, GPS_RAW_INT stays the receiver's fix, and
    ODOMETRY's reset_counter counts the start of fusion and an injected EKF reset."""
    truth = hover((5.0, 5.0, -20.0), 10.0)
    drifted = replace(truth, pos_ned_m=truth.pos_ned_m + [2.0, 1.0, 0.0])
    fusion = VisionFusion(FusionConfig.from_px4_params({"EKF2_EV_CTRL": 11, "EKF2_GPS_CTRL": 6}))
    with start_mock(link_port, constant_state(drifted), fusion=fusion) as ap:
        companion.pump(lambda m: m.get_type() == "HEARTBEAT")
        first = companion.pump(lambda m: m.get_type() == "LOCAL_POSITION_NED")
        assert first is not None and first.x == pytest.approx(7.0, abs=1e-3)
        odo0 = companion.pump(lambda m: m.get_type() == "ODOMETRY")
        assert odo0 is not None and odo0.reset_counter == 0 and odo0.frame_id == mavlink2.MAV_FRAME_LOCAL_NED
        cov = list(np.diag([0.05**2] * 3 + [0.01**2] * 3)[np.triu_indices(6)])
        mav = companion.mav
        for _ in range(45):  # 1.5 s at 30 Hz
            mav.send(mav.vision_position_estimate_encode(monotonic_usec(), 5.0, 5.0, -20.0, 0.0, 0.0,
                                                         math.radians(10.0), cov, 0))
            companion.pump(timeout_s=1 / 30)
        companion.log.clear()
        last = companion.pump(lambda m: m.get_type() == "LOCAL_POSITION_NED")
        gps = companion.pump(lambda m: m.get_type() == "GPS_RAW_INT")
        odo = companion.pump(lambda m: m.get_type() == "ODOMETRY")
        ap.inject_reset((0.0, 3.0, 0.0))
        companion.log.clear()
        odo2 = companion.pump(lambda m: m.get_type() == "ODOMETRY")
    assert ap.error is None and fusion.stats.position_accepted >= 40
    assert last is not None and math.hypot(last.x - 5.0, last.y - 5.0) < 0.15  # telemetry now follows vision
    assert gps is not None and ned_to_geodetic(drifted.pos_ned_m, HOME).lat_deg == pytest.approx(gps.lat * 1e-7,
                                                                                                  abs=2e-7)
    assert odo is not None and odo.reset_counter == 2  # PX4 reset its position and yaw onto the first estimate
    assert odo2 is not None and odo2.reset_counter == 3 and odo2.y == pytest.approx(last.y + 3.0, abs=0.1)
    assert len(ap.published_states()) > 50


def test_inject_reset_needs_fusion(link_port: int) -> None:
    ap = MockAutopilot(constant_state(hover()), MockAutopilotConfig(port=link_port))
    with pytest.raises(ValidationError, match="fusion"):
        ap.inject_reset((1.0, 0.0, 0.0))


def test_the_apps_link_reads_the_ekf_reset_counter_through_mavsdk() -> None:
    """Real MAVSDK (the app's MavsdkLink): ODOMETRY's reset_counter changes when the mock's EKF resets."""
    import asyncio
    import contextlib

    from companion.io.mavsdk_link import LinkConfig, MavsdkLink

    fusion = VisionFusion(FusionConfig.from_px4_params({"EKF2_EV_CTRL": 11, "EKF2_GPS_CTRL": 7}))
    ap = MockAutopilot(constant_state(hover()), MockAutopilotConfig(port=free_udp_port(), home=HOME), fusion=fusion)

    async def main() -> list[int]:
        seen: list[int] = []
        async with MavsdkLink(LinkConfig(url=f"udpin://127.0.0.1:{ap.config.port}", connect_timeout_s=8.0)) as link:
            gen = link.reset_counter()
            async with contextlib.aclosing(gen):
                async for _t, counter in gen:
                    seen.append(counter)
                    if len(seen) == 5:
                        ap.inject_reset((0.0, 2.0, 0.0), math.radians(1.0))
                    if counter != seen[0] or len(seen) > 200:
                        break
        return seen

    with ap:
        seen = asyncio.run(asyncio.wait_for(main(), 20.0))
    assert ap.error is None
    assert seen[0] == 0 and seen[-1] == 2  # a position and a yaw reset
