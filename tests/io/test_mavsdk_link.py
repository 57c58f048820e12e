"""Real MAVSDK (native binding) talking real MAVLink over loopback UDP to the PX4-like mock autopilot.

Each test starts its own mock on a free port and its own MAVSDK instance, and closes both.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import threading
import time
from collections.abc import AsyncGenerator, Callable, Coroutine, Iterator
from dataclasses import replace
from typing import Any, TypeVar

import numpy as np
import pytest

from companion.core.frames import GeodeticPoint, geodetic_to_ned, quat_angle_rad
from companion.errors import ConfigError, LinkError, ValidationError
from companion.io.mavsdk_link import (
    LinkConfig,
    MavsdkLink,
    OdometryFrame,
    StatusSeverity,
    TelemetryRates,
    covariance_21,
    pose_covariance_from_sigmas,
)
from companion.io.telemetry import (
    AttitudeSample,
    FlightState,
    HomeSample,
    PoseStatus,
    PositionSample,
    TelemetryBuffer,
)
from sitl.mock_autopilot import (
    EstimateMessage,
    MockAutopilot,
    MockAutopilotConfig,
    Px4FlightMode,
    StreamRates,
    VehicleState,
    circle_state,
    free_udp_port,
    monotonic_usec,
)

T = TypeVar("T")
HOME = GeodeticPoint(54.1234567, 7.6543210, 12.5)
STATE_FN = circle_state((5.0, -3.0, -30.0), radius_m=15.0, period_s=40.0, t0_usec=0)


def run(coro: Coroutine[Any, Any, T], timeout_s: float = 20.0) -> T:
    return asyncio.run(asyncio.wait_for(coro, timeout_s))


@pytest.fixture
def mock() -> Iterator[MockAutopilot]:
    ap = MockAutopilot(STATE_FN, MockAutopilotConfig(port=free_udp_port(), home=HOME))
    with ap:
        yield ap
    assert ap.error is None


def link_config(mock: MockAutopilot, **kw: Any) -> LinkConfig:
    return LinkConfig(url=f"udpin://127.0.0.1:{mock.config.port}", connect_timeout_s=8.0, latency_usec=0, **kw)


async def take(gen: AsyncGenerator[T, None], n: int) -> list[T]:
    out: list[T] = []
    async with contextlib.aclosing(gen):
        async for item in gen:
            out.append(item)
            if len(out) >= n:
                break
    return out


def test_telemetry_arrives_and_matches_the_state_fn(mock: MockAutopilot) -> None:
    async def main() -> tuple[Any, ...]:
        async with MavsdkLink(link_config(mock)) as link:
            buf = TelemetryBuffer()
            att, pos, home, flight = await asyncio.gather(
                take(link.attitude(), 40), take(link.position(), 25), take(link.home(), 1),
                take(link.flight_state(), 1))
            for s in att + pos:
                buf.add(s)
            return att, pos, home, flight, buf, dict(link.rate_results)

    att, pos, home, flight, buf, rates = run(main())
    assert all(isinstance(a, AttitudeSample) for a in att) and all(isinstance(p, PositionSample) for p in pos)
    # Stamps are on our monotonic clock: the state fn at the stamp is what was sent (the circle moves at
    # 2.4 m/s and turns 9 deg/s, so a stamp off by 50 ms would be 0.12 m / 0.45 deg out).
    for p in pos:
        truth = STATE_FN(p.time_usec)
        assert np.linalg.norm(np.subtract(p.pos_ned_m, truth.pos_ned_m)) < 0.06
        assert np.allclose(p.vel_ned_m_s, truth.vel_ned_m_s, atol=0.02)
    for a in att:
        assert a.autopilot_time_usec is not None  # MAVSDK passes ATTITUDE_QUATERNION's time_boot_ms on
        assert math.degrees(quat_angle_rad(a.q_wxyz, STATE_FN(a.time_usec).q_wxyz)) < 0.3
    # The buffer built from them interpolates the same trajectory between samples. A loaded machine can stall
    # a stream for a moment; the buffer then reports a gap there (never a pose): query between every pair of
    # attitude samples inside the position span and check each answer.
    t0, t1 = max(att[0].time_usec, pos[0].time_usec), min(att[-1].time_usec, pos[-1].time_usec)
    pairs = zip(att[:-1], att[1:], strict=True)
    queries = [(a.time_usec + b.time_usec) // 2 for a, b in pairs if t0 <= a.time_usec < b.time_usec <= t1]
    answers = [(t, buf.pose_at(t)) for t in queries]
    good = [(t, look) for t, look in answers if look.ok]
    assert len(good) >= len(queries) // 2 > 0
    for t, look in answers:
        if look.ok:
            assert look.T_world_body is not None
            assert np.linalg.norm(look.T_world_body.t - STATE_FN(t).pos_ned_m) < 0.06
        else:
            assert look.T_world_body is None and look.status is PoseStatus.GAP, look
    # home and flight state
    (h,) = home
    assert isinstance(h, HomeSample)
    assert (h.lat_deg, h.lon_deg, h.alt_m) == pytest.approx((HOME.lat_deg, HOME.lon_deg, HOME.alt_m), abs=1e-6)
    (f,) = flight
    assert f == FlightState(True, True, "MISSION", f.time_usec)
    assert rates and all(rates.values())  # every set_rate_* was acknowledged


def test_set_rates_reach_the_autopilot(mock: MockAutopilot) -> None:
    rates = TelemetryRates(attitude_quaternion_hz=40.0, position_velocity_ned_hz=20.0, imu_hz=0.0,
                           raw_gps_hz=2.0, home_hz=0.5, in_air_hz=2.0)

    async def main() -> None:
        async with MavsdkLink(link_config(mock, rates=rates)):
            pass

    run(main())
    hz = mock.stream_rates_hz()
    assert hz["ATTITUDE_QUATERNION"] == pytest.approx(40.0)
    assert hz["LOCAL_POSITION_NED"] == pytest.approx(20.0)
    assert hz["GPS_RAW_INT"] == pytest.approx(2.0)
    assert hz["HOME_POSITION"] == pytest.approx(0.5)
    assert hz["HIGHRES_IMU"] == pytest.approx(mock.config.rates.highres_imu_hz)  # 0 = left alone


def test_estimates_arrive_with_frame_pose_covariance_and_reset_counter(mock: MockAutopilot) -> None:
    cov = pose_covariance_from_sigmas([0.05, 0.06, 0.08], [0.004, 0.005, 0.01])
    cov[1] = 0.0007  # an off-diagonal x-y term
    sent: dict[str, int] = {}

    async def main() -> None:
        async with MavsdkLink(link_config(mock)) as link:
            # let TIMESYNC converge, as it would in flight (MAVSDK answers the autopilot's requests only
            # after its own exchange, which it starts every 5 s: usually < 1 s after connect, at most ~5 s)
            assert await asyncio.to_thread(mock.wait_for, lambda m: m.timesync_offset_usec is not None, 8.0)
            sent["vpe"] = monotonic_usec() - 40_000  # a pose valid 40 ms ago (frame capture time)
            await link.send_vision_position_estimate(sent["vpe"], [12.5, -3.25, -41.0], [0.02, -0.03, 1.2],
                                                     cov, reset_counter=3)
            sent["odom_frd"] = monotonic_usec()
            await link.send_odometry(sent["odom_frd"], [1.0, 2.0, -3.0], [0.9238795, 0.0, 0.0, 0.3826834],
                                     frame=OdometryFrame.LOCAL_FRD, pose_covariance=np.diag(np.full(6, 0.01)),
                                     reset_counter=4, quality_percent=80, vel_body_m_s=[1.0, 0.0, 0.0])
            await link.send_odometry(monotonic_usec(), [1.0, 2.0, -3.0], [1.0, 0.0, 0.0, 0.0],
                                     frame=OdometryFrame.MOCAP_NED)
            await link.send_vision_position_estimate(monotonic_usec(), [0.0, 0.0, 0.0], [0.0, 0.0, 0.0],
                                                     None, reset_counter=260)
            assert await asyncio.to_thread(mock.wait_for, lambda m: len(m.estimates()) >= 4, 3.0)

    run(main())
    vpe, frd, mocap, unknown = mock.estimates()
    assert vpe.message is EstimateMessage.VISION_POSITION_ESTIMATE and vpe.frame == "MAV_FRAME_LOCAL_NED"
    assert vpe.pos_m == pytest.approx((12.5, -3.25, -41.0), abs=1e-5)
    assert vpe.rpy_rad == pytest.approx((0.02, -0.03, 1.2), abs=1e-6)
    assert vpe.covariance_21 == pytest.approx(cov, rel=1e-6)
    assert vpe.reset_counter == 3
    assert (vpe.source_system, vpe.source_component) == (1, 195)  # MAVSDK's companion-computer identity
    # time_usec survives the trip: MAVSDK maps it to autopilot time, the autopilot maps it back
    assert abs(vpe.synced_time_usec - sent["vpe"]) < 5_000
    assert vpe.arrival_time_usec - vpe.synced_time_usec > 30_000  # the age is visible to the autopilot

    assert frd.message is EstimateMessage.ODOMETRY and frd.frame == "MAV_FRAME_LOCAL_FRD"
    assert frd.child_frame == "MAV_FRAME_BODY_FRD"
    assert frd.q_wxyz == pytest.approx((0.9238795, 0.0, 0.0, 0.3826834), abs=1e-6)
    assert frd.rpy_rad[2] == pytest.approx(math.pi / 4, abs=1e-5)
    assert frd.covariance_known and frd.covariance_21[0] == pytest.approx(0.01)
    assert frd.vel_m_s == pytest.approx((1.0, 0.0, 0.0))
    assert (frd.reset_counter, frd.quality_percent, frd.estimator_type) == (4, 80, 2)  # MAV_ESTIMATOR_TYPE_VISION
    assert mocap.frame == "MAV_FRAME_MOCAP_NED"
    assert all(math.isnan(v) for v in mocap.vel_m_s or ())  # velocity not given -> NaN (unknown)
    assert not unknown.covariance_known and math.isnan(unknown.covariance_21[0])  # None -> MAVLink "unknown"
    assert unknown.reset_counter == 260 % 256


def test_bad_estimates_are_refused_before_sending(mock: MockAutopilot) -> None:
    async def main() -> None:
        async with MavsdkLink(link_config(mock)) as link:
            t = monotonic_usec()
            with pytest.raises(ValidationError, match="pos_ned_m"):
                await link.send_vision_position_estimate(t, [1.0, math.nan, 0.0], [0.0, 0.0, 0.0])
            with pytest.raises(ValidationError, match="rpy_rad"):
                await link.send_vision_position_estimate(t, [1.0, 2.0, 0.0], [0.0, math.inf, 0.0])
            with pytest.raises(ValidationError, match="covariance"):
                await link.send_vision_position_estimate(t, [1.0, 2.0, 0.0], [0.0, 0.0, 0.0], [math.nan] * 21)
            with pytest.raises(ValidationError, match="covariance"):
                await link.send_vision_position_estimate(t, [1.0, 2.0, 0.0], [0.0, 0.0, 0.0], [0.1] * 20)
            with pytest.raises(ValidationError, match="q_wxyz"):
                await link.send_odometry(t, [0.0, 0.0, 0.0], [math.nan, 0.0, 0.0, 1.0])
            with pytest.raises(ValidationError, match="unit quaternion"):
                await link.send_odometry(t, [0.0, 0.0, 0.0], [2.0, 0.0, 0.0, 0.0])
            with pytest.raises(ValidationError, match="time_usec"):
                await link.send_vision_position_estimate(0, [1.0, 2.0, 0.0], [0.0, 0.0, 0.0])
            # the link still works, and only this one arrives
            await link.send_vision_position_estimate(t, [1.0, 2.0, 0.0], [0.0, 0.0, 0.0])
            assert await asyncio.to_thread(mock.wait_for, lambda m: len(m.estimates()) >= 1, 3.0)
            await asyncio.sleep(0.2)

    run(main())
    (only,) = mock.estimates()
    assert only.pos_m == pytest.approx((1.0, 2.0, 0.0))


def test_status_text_reaches_the_autopilot(mock: MockAutopilot) -> None:
    long_text = "turbine lost: camera blocked, holding last estimate for " + "x" * 60

    async def main() -> None:
        async with MavsdkLink(link_config(mock)) as link:
            await link.send_status_text(StatusSeverity.WARNING, "tracking   degraded")
            await link.send_status_text(StatusSeverity.INFO, long_text)
            assert await asyncio.to_thread(mock.wait_for, lambda m: len(m.status_texts()) >= 2, 3.0)

    run(main())
    first, second = mock.status_texts()
    assert (first.severity, first.text) == (4, "tracking degraded")  # MAV_SEVERITY_WARNING
    assert (second.severity, second.text) == (6, long_text)  # chunked by MAVSDK, reassembled by the mock


def test_subscriptions_clean_up_on_break_and_on_close(mock: MockAutopilot) -> None:
    async def main() -> None:
        link = MavsdkLink(link_config(mock))
        await link.connect()
        direct = link._direct  # the streams are mavlink_direct subscriptions; HEARTBEAT and TIMESYNC are watched
        watched = len(direct._subscriptions)
        assert watched == 2
        await take(link.attitude(), 3)  # aclosing + break -> unsubscribed at once
        assert len(direct._subscriptions) == watched
        task = asyncio.ensure_future(take(link.imu(), 10_000))
        await asyncio.sleep(0.2)
        assert len(direct._subscriptions) == watched + 1
        task.cancel()  # cancelling the consuming task -> unsubscribed
        await asyncio.gather(task, return_exceptions=True)
        assert len(direct._subscriptions) == watched
        gen = link.position()
        pending = asyncio.ensure_future(take(gen, 10_000))
        await asyncio.sleep(0.3)
        assert len(direct._subscriptions) == watched + 1  # live while iterated
        await link.close()  # ends the open generator instead of leaving it waiting forever
        assert len(await asyncio.wait_for(pending, 2.0)) > 0
        assert not direct._subscriptions
        with pytest.raises(LinkError):
            link.attitude()

    run(main())


def test_connection_timeout_is_one_line_link_error() -> None:
    port = free_udp_port()

    async def main() -> None:
        async with MavsdkLink(LinkConfig(url=f"udpin://127.0.0.1:{port}", connect_timeout_s=0.5)):
            pass

    with pytest.raises(LinkError) as info:
        run(main())
    msg = str(info.value)
    assert "no autopilot heard" in msg and str(port) in msg and "\n" not in msg


def test_mode_change_and_disarm_are_seen() -> None:
    state: dict[str, Any] = {"mode": Px4FlightMode.POSCTL, "armed": True}

    def fn(t: int) -> VehicleState:
        return replace(STATE_FN(t), flight_mode=state["mode"], armed=state["armed"])

    async def main(ap: MockAutopilot) -> list[FlightState]:
        async with MavsdkLink(link_config(ap)) as link:
            gen = link.flight_state()
            seen = [await gen.__anext__()]
            state["mode"] = Px4FlightMode.HOLD
            seen.append(await gen.__anext__())
            state["armed"] = False
            seen.append(await gen.__anext__())
            await gen.aclose()
            return seen

    fast_heartbeat = StreamRates(heartbeat_hz=4.0)  # armed and mode ride on HEARTBEAT (PX4: 1 Hz)
    with MockAutopilot(fn, MockAutopilotConfig(port=free_udp_port(), rates=fast_heartbeat)) as ap:
        seen = run(main(ap))
    assert [(s.armed, s.flight_mode) for s in seen] == [(True, "POSCTL"), (True, "HOLD"), (False, "HOLD")]


def test_connection_state_follows_the_heartbeat() -> None:
    ap = MockAutopilot(STATE_FN, MockAutopilotConfig(port=free_udp_port())).start()

    async def main() -> list[bool]:
        try:
            async with MavsdkLink(link_config(ap)) as link, contextlib.aclosing(link.connection()) as gen:
                first = await gen.__anext__()
                await asyncio.to_thread(ap.stop)  # the autopilot goes silent
                lost = await asyncio.wait_for(gen.__anext__(), 8.0)
                return [first.connected, lost.connected, link.connected]
        finally:
            ap.stop()

    assert run(main()) == [True, False, False]


def test_config_and_covariance_validation() -> None:
    for good in ("udpin://0.0.0.0:14540", "tcpout://10.41.1.1:5760", "serial:///dev/ttyUSB0:921600"):
        assert LinkConfig(url=good).url == good
    for bad in ("udp:14540", "udpin://0.0.0.0", "serial:///dev/ttyUSB0", "http://x:80", "udpin://0.0.0.0:70000"):
        with pytest.raises(ConfigError, match="connection url"):
            LinkConfig(url=bad)
    full = np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    full[0, 5] = full[5, 0] = 0.5
    tri = covariance_21("c", full)
    assert len(tri) == 21 and tri[5] == 0.5 and tri[20] == 6.0
    assert math.isnan(covariance_21("c", None)[0])
    asym = full.copy()
    asym[1, 2] = 0.3
    with pytest.raises(ValidationError, match="symmetric"):
        covariance_21("c", asym)
    with pytest.raises(ValidationError, match="negative"):
        covariance_21("c", -np.eye(6))


class Rogue:
    """A pymavlink sender on the autopilot's system id (1) with another component id, sending from the autopilot's
    own UDP address (as a MAVLink router or a relay on the autopilot's link forwards it; the app's gate,
    companion.io.mavlink_gate, already drops other addresses): it streams a wild LOCAL_POSITION_NED (x 955 m,
    vx -1403 m/s, issue 20), a flipped ATTITUDE_QUATERNION, a HEARTBEAT claiming to be a PX4 quadrotor and
    TIMESYNC answers with a clock 1000 s ahead, at 50 Hz."""

    def __init__(self, mock: MockAutopilot, component_id: int = 99) -> None:
        from pymavlink.dialects.v20 import common as mavlink2

        self.m = mavlink2
        self.sock = mock._sock  # the autopilot's socket: same source address (sendto is thread-safe)
        self.dest = (mock.config.host, mock.config.port)
        self.mav = mavlink2.MAVLink(self, srcSystem=1, srcComponent=component_id)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def write(self, buf: bytes) -> None:
        with contextlib.suppress(OSError):
            self.sock.sendto(buf, self.dest)

    def _run(self) -> None:
        m, k = self.m, 0
        while not self.stop.is_set():
            k += 1
            self.mav.send(self.mav.local_position_ned_encode(k * 20, 955.0, 0.0, -30.0, -1403.0, 0.0, 0.0))
            self.mav.send(self.mav.attitude_quaternion_encode(k * 20, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0))
            if k % 10 == 1:
                self.mav.send(self.mav.heartbeat_encode(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, 0, 0, 4, 3))
                self.mav.send(self.mav.timesync_encode(time.monotonic_ns() + 1000 * 10**9, 12345))
            time.sleep(0.02)

    def __enter__(self) -> Rogue:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(2.0)


def test_a_rogue_component_on_the_autopilot_system_is_ignored_counted_and_its_timesync_flagged(
        mock: MockAutopilot) -> None:
    async def main(rogue: Rogue) -> tuple[Any, ...]:
        async with MavsdkLink(link_config(mock)) as link:
            rogue.__enter__()
            att, pos = await asyncio.gather(take(link.attitude(), 60), take(link.position(), 40))
            assert await asyncio.to_thread(lambda: _wait(lambda: link.trust().timesync_suspect, 3.0))
            suspect = link.trust()
            rogue.__exit__()  # the stranger goes; the autopilot's next TIMESYNC answer (MAVSDK asks every 5 s)
            assert await asyncio.to_thread(lambda: _wait(lambda: not link.trust().timesync_suspect, 8.0))
            return att, pos, suspect, link.trust()

    rogue = Rogue(mock)
    try:
        att, pos, suspect, after = run(main(rogue), 40.0)
    finally:
        rogue.stop.set()
    for p in pos:  # nothing of the rogue's: every sample is the autopilot's circle
        assert np.linalg.norm(np.subtract(p.pos_ned_m, STATE_FN(p.time_usec).pos_ned_m)) < 0.1
    for a in att:
        assert math.degrees(quat_angle_rad(a.q_wxyz, STATE_FN(a.time_usec).q_wxyz)) < 0.5
    assert suspect.autopilot == (1, 1)
    assert suspect.foreign["1/99 LOCAL_POSITION_NED"] > 10 and suspect.foreign["1/99 ATTITUDE_QUATERNION"] > 10
    assert suspect.rogue_autopilots == ((1, 99),)
    assert suspect.stranger_timesync_from == (1, 99)
    assert suspect.last_heard_usec is not None and suspect.last_heartbeat_usec is not None
    assert not after.timesync_suspect and after.timesync_usec is not None


def _wait(pred: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return False


def test_our_heartbeat_reports_active_or_standby(mock: MockAutopilot) -> None:
    """MAVSDK's own HEARTBEAT says MAV_STATE_UNINIT (0); through the gate the app reports its state."""

    async def main() -> list[int]:
        async with MavsdkLink(link_config(mock)) as link:
            ours = (1, 195)
            assert await asyncio.to_thread(mock.wait_for, lambda m: ours in m.companion_status(), 3.0)
            seen = [mock.companion_status()[ours]]
            for state in (4, 3):  # ACTIVE, STANDBY
                assert link.set_system_status(state)
                assert await asyncio.to_thread(mock.wait_for, lambda m, s=state: m.companion_status()[ours] == s, 3.0)
                seen.append(mock.companion_status()[ours])
            with pytest.raises(ValidationError, match="MAV_STATE"):
                link.set_system_status(9)
            return seen

    assert run(main()) == [0, 4, 3]


class _TimesyncRogue(Rogue):
    """The rogue, and with each of its messages (100 Hz) a TIMESYNC request with a forged time 1000 s ahead
    (``tc1`` 0, ``ts1``): ten times the autopilot's own TIMESYNC rate, enough to take over any clock fit fed
    with them."""

    def write(self, buf: bytes) -> None:
        super().write(buf)
        if buf[7:10] != b"\x6f\x00\x00":  # not itself a TIMESYNC (msgid 111)
            mav = self.m.MAVLink(None, srcSystem=1, srcComponent=99)
            super().write(mav.timesync_encode(0, time.monotonic_ns() + 10**12).pack(mav))


def test_a_strangers_timesync_never_moves_the_stamps_we_send(mock: MockAutopilot) -> None:
    """Only the bound autopilot's TIMESYNC sets the time base of what we send (issue 20: a TIMESYNC answer from 1/99
    once shifted ``usec`` by +1000 s). While a rogue 1/99 streams answers and requests with a clock 1000 s ahead,
    every estimate we stamp with our clock arrives stamped on the autopilot's own clock, as before the rogue
    came, and the autopilot's TIMESYNC offset (from our answers to its requests) does not move."""

    async def send_some(link: MavsdkLink, n: int) -> None:
        for _ in range(n):
            await link.send_vision_position_estimate(monotonic_usec(), (1.0, 2.0, -3.0), (0.0, 0.0, 0.1))
            await asyncio.sleep(0.02)

    async def main(rogue: Rogue) -> tuple[int, Any]:
        async with MavsdkLink(link_config(mock)) as link:
            # the mapping exists once the autopilot's first TIMESYNC came (the mock asks at 10 Hz)
            assert await asyncio.to_thread(lambda: _wait(lambda: link.autopilot_time_usec(monotonic_usec())
                                                         is not None, 5.0))
            await send_some(link, 20)
            before = len(mock.estimates())
            # the mock's own TIMESYNC offset, from our answers to its requests (PX4 maps our usec through it)
            assert await asyncio.to_thread(mock.wait_for, lambda m: m.timesync_offset_usec is not None, 5.0)
            offsets.append(mock.timesync_offset_usec)
            rogue.__enter__()
            assert await asyncio.to_thread(lambda: _wait(lambda: "1/99 HEARTBEAT" in link.trust().foreign, 3.0))
            await send_some(link, 60)  # 1.2 s: some 60 of the rogue's answers and requests meanwhile
            await asyncio.to_thread(mock.wait_for, lambda m: len(m.estimates()) >= before + 60, 3.0)
            offsets.append(mock.timesync_offset_usec)
            rogue.__exit__()
            return before, link.trust()

    rogue = _TimesyncRogue(mock)
    offsets: list[float | None] = []
    try:
        before, trust = run(main(rogue), 40.0)
    finally:
        rogue.stop.set()
    received = mock.estimates()
    assert before >= 15 and len(received) >= before + 50
    for e in received:  # usec on the autopilot's boot clock: its arrival less the delay (no timing assert: a loaded
        # machine delays the sending by up to a second; the rogue's clock is 1000 s off)
        age_s = (mock._boot_us(e.arrival_time_usec) - e.time_usec) / 1e6
        assert -10.0 < age_s < 10.0, (age_s, e)
    # our answers to the autopilot's TIMESYNC requests stayed on its clock too (a corrupted answer once moved the
    # mock's offset by ~1000 s, and PX4 places every estimate through it)
    assert offsets[0] is not None and offsets[1] is not None and abs(offsets[1] - offsets[0]) < 1e6, offsets
    assert trust.stranger_timesync_from == (1, 99) and trust.foreign["1/99 TIMESYNC"] >= 4  # it was heard


def test_gps_raw_int_carries_the_receivers_fix_and_its_loss() -> None:
    """GPS_RAW_INT is the receiver's own fix (the mock's ``gnss_fn``), not the EKF's position; without a fix
    the sample says so (``fix_type`` 0), so the app never anchors to a receiver's stale or zero position."""
    offset = np.array([1.5, -2.0, 0.5])
    fix = [True]

    def gnss_fn(now_usec: int) -> tuple[np.ndarray, np.ndarray, bool]:
        s = STATE_FN(now_usec)
        return np.asarray(s.pos_ned_m) + offset, np.asarray(s.vel_ned_m_s), fix[0]

    rates = replace(StreamRates(), gps_raw_int_hz=20.0)
    cfg = MockAutopilotConfig(port=free_udp_port(), home=HOME, rates=rates)

    async def main() -> tuple[list[Any], list[Any]]:
        async with MavsdkLink(link_config(ap)) as link:
            with_fix = await take(link.gps(), 10)
            fix[0] = False
            await asyncio.sleep(0.2)
            without = await take(link.gps(), 10)
            return with_fix, without

    with MockAutopilot(STATE_FN, cfg, gnss_fn=gnss_fn) as ap:
        with_fix, without = run(main())
    assert ap.error is None
    for g in with_fix:
        assert g.has_3d_fix
        truth = np.asarray(STATE_FN(g.time_usec).pos_ned_m)
        ned = geodetic_to_ned(GeodeticPoint(g.lat_deg, g.lon_deg, g.alt_amsl_m), HOME)
        assert np.linalg.norm(ned[:2] - (truth + offset)[:2]) < 0.3  # the receiver's offset, not the nav state
    assert any(not g.has_3d_fix for g in without) and not without[-1].has_3d_fix
