"""TelemetryIntake: real MAVSDK over loopback UDP from the mock autopilot, with a rogue component and junk samples
injected on the wire; the guard's stop/resume, covariance growth and max_telemetry_age_s."""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from companion.app.telemetry_intake import TelemetryIntake
from companion.core.frames import quat_angle_rad, quat_wxyz_from_rotation
from companion.core.telemetry_filter import PositionSmoother
from companion.core.telemetry_gate import TelemetryGateConfig
from companion.errors import ValidationError
from companion.io.mavsdk_link import LinkConfig, LinkTrust, MavsdkLink
from companion.io.telemetry import AttitudeSample, PositionSample, TelemetryBuffer
from sitl.mock_autopilot import MockAutopilot, MockAutopilotConfig, circle_state, free_udp_port, monotonic_usec

STATE_FN = circle_state((5.0, -3.0, -30.0), radius_m=15.0, period_s=40.0, t0_usec=0)


class Sender:
    """pymavlink as system 1 / ``component_id``, sending from the mock autopilot's own UDP address: what a MAVLink
    router or a relay on the autopilot's link forwards (the app's gate already drops every other address)."""

    def __init__(self, mock: MockAutopilot, component_id: int) -> None:
        self.sock = mock._sock  # the autopilot's socket (sendto is thread-safe)
        self.dest = (mock.config.host, mock.config.port)
        self.mav = mavlink2.MAVLink(self, srcSystem=1, srcComponent=component_id)

    def write(self, buf: bytes) -> None:
        with contextlib.suppress(OSError):
            self.sock.sendto(buf, self.dest)

    def close(self) -> None:
        pass


@pytest.fixture
def mock() -> Iterator[MockAutopilot]:
    ap = MockAutopilot(STATE_FN, MockAutopilotConfig(port=free_udp_port()))
    with ap:
        yield ap
    assert ap.error is None


def link_config(mock: MockAutopilot) -> LinkConfig:
    return LinkConfig(url=f"udpin://127.0.0.1:{mock.config.port}", connect_timeout_s=8.0, latency_usec=0)


def intake(**kw: Any) -> TelemetryIntake:
    return TelemetryIntake(TelemetryBuffer(), PositionSmoother(), TelemetryGateConfig(), **kw)


async def pump(link: MavsdkLink, it: TelemetryIntake, seconds: float, during: Callable[[float], None]) -> None:
    """Feed the link's attitude and position into ``it`` for ``seconds``; ``during(elapsed_s)`` every 10 ms."""

    async def stream(gen: Any, handle: Callable[[Any], bool]) -> None:
        async with contextlib.aclosing(gen):
            async for s in gen:
                handle(s)

    tasks = [asyncio.ensure_future(stream(link.attitude(), it.on_attitude)),
             asyncio.ensure_future(stream(link.position(), it.on_position))]
    t0 = time.monotonic()
    while (el := time.monotonic() - t0) < seconds:
        during(el)
        await asyncio.sleep(0.01)
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)


def check_buffer_is_the_autopilots(it: TelemetryIntake, tol_m: float) -> int:
    """Every stored pose is the mock's circle (within ``tol_m`` after smoothing); returns how many were checked."""
    t_end = it.buffer.latest_time_usec()
    assert t_end is not None
    n = 0
    for k in range(1, 120):
        t = t_end - k * 10_000
        look = it.buffer.pose_at(t)
        if not look.ok:
            continue
        assert look.T_world_body is not None
        truth = STATE_FN(t)
        assert np.linalg.norm(look.T_world_body.t - truth.pos_ned_m) < tol_m, (k, look.T_world_body.t)
        assert math.degrees(quat_angle_rad(look.T_world_body.q_wxyz, truth.q_wxyz)) < 2.0
        n += 1
    return n


def test_a_rogue_component_never_reaches_the_buffer_and_is_counted(mock: MockAutopilot) -> None:
    rogue = Sender(mock, 99)
    it = intake()
    beats: list[float] = []

    def send(_el: float) -> None:  # the wild telemetry of issue 20, from 1/99, at 100 Hz
        if len(beats) < _el:  # and a HEARTBEAT a second, as a gimbal would (MAV_TYPE_GIMBAL, MAV_AUTOPILOT_INVALID)
            beats.append(_el)
            rogue.mav.send(rogue.mav.heartbeat_encode(26, 8, 0, 0, 4, 3))
        rogue.mav.send(rogue.mav.local_position_ned_encode(1000, 955.0, 0.0, -30.0, -1403.0, 0.0, 0.0))
        rogue.mav.send(rogue.mav.attitude_quaternion_encode(1000, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0))

    async def main() -> LinkTrust:
        async with MavsdkLink(link_config(mock)) as link:
            await pump(link, it, 2.0, send)
            return link.trust()

    try:
        trust = asyncio.run(asyncio.wait_for(main(), 30.0))
    finally:
        rogue.close()
    assert trust.foreign["1/99 LOCAL_POSITION_NED"] > 50 and trust.foreign["1/99 ATTITUDE_QUATERNION"] > 50
    # they never reached the gate: the link dropped (and counted) them; a leak would have the gate reject every
    # one of the ~2 x 100 Hz wild samples. And none of the autopilot's own: once 51 were, in a full-suite run (a
    # late first sample at start-up, whose stamp the clock mapping then corrected; the gate's STAMP_SETTLE_S)
    assert it.rejected == 0, it.gate.rejected
    # 0.3 m: the stamps' error on a loaded machine; one wild sample smoothed in would be metres off
    assert check_buffer_is_the_autopilots(it, 0.3) > 50


def test_junk_from_the_autopilot_itself_is_rejected_and_never_smoothed(mock: MockAutopilot) -> None:
    # The same ids as the autopilot (1/1): the link cannot tell these apart, the gate must.
    spoof = Sender(mock, 1)
    it = intake()
    sent: list[str] = []

    def inject(el: float) -> None:
        if el > 0.8 and "wild" not in sent:
            sent.append("wild")  # one junk sample, as in issue 20
            spoof.mav.send(spoof.mav.local_position_ned_encode(1000, 955.0, 0.0, -30.0, -1403.0, 0.0, 0.0))
        if el > 1.2 and "nan" not in sent:
            sent.append("nan")
            spoof.mav.send(spoof.mav.local_position_ned_encode(1000, math.nan, 0.0, -30.0, 0.0, 0.0, 0.0))
            q = quat_wxyz_from_rotation(np.diag([1.0, -1.0, -1.0]))  # upside down
            spoof.mav.send(spoof.mav.attitude_quaternion_encode(1000, *q, 0.0, 0.0, 0.0, (0.0,) * 4))
            spoof.mav.send(spoof.mav.attitude_quaternion_encode(1000, math.inf, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))

    async def main() -> None:
        async with MavsdkLink(link_config(mock)) as link:
            await pump(link, it, 2.5, inject)

    try:
        asyncio.run(asyncio.wait_for(main(), 30.0))
    finally:
        spoof.close()
    rej = it.gate.rejected  # the flipped attitude is caught by its stamp (time_boot_ms 1 s) or its rotation
    assert "LOCAL_POSITION_NED.vx/vy/vz" in rej and sum(k.startswith("ATTITUDE_QUATERNION") for k in rej) >= 2, rej
    assert it.rejected >= 4, it.gate.rejected
    # the smoother never saw them: the stored positions are the autopilot's circle (one wild sample smoothed in
    # would put them ~6 m off: 955 m x dt / tau_s)
    assert check_buffer_is_the_autopilots(it, 0.3) > 50
    d = it.guard(monotonic_usec())
    assert d.send and d.reason == "doubtful" and d.inflation_6x6 is not None  # sent, with more covariance
    assert d.inflation_6x6[0, 0] == pytest.approx(2.5**2)


class FakeClock:
    def __init__(self) -> None:
        self.t = 10_000_000

    def __call__(self) -> int:
        return self.t


def filled_intake(clock: FakeClock, until_usec: int, **kw: Any) -> TelemetryIntake:
    it = TelemetryIntake(TelemetryBuffer(), PositionSmoother(), TelemetryGateConfig(), clock=clock, **kw)
    for t in range(until_usec - 2_000_000, until_usec + 1, 20_000):
        it.on_attitude(AttitudeSample(t, (1.0, 0.0, 0.0, 0.0)))
        it.on_position(PositionSample(t, (0.0, 0.0, -10.0), (0.0, 0.0, 0.0)))
    return it


def test_max_telemetry_age_stops_the_sending() -> None:
    clock = FakeClock()
    it = filled_intake(clock, clock.t, max_telemetry_age_s=0.3)
    assert it.guard(clock.t + 200_000).send
    d = it.guard(clock.t + 400_000)
    assert not d.send and d.reason == "telemetry 0.40 s old" and not d.texts
    with pytest.raises(ValueError, match="max_telemetry_age_s"):
        intake(max_telemetry_age_s=0.0)


def test_the_pose_to_publish_is_the_newest_telemetry_when_now_is_out_of_reach() -> None:
    clock = FakeClock()
    it = filled_intake(clock, clock.t, max_telemetry_age_s=0.3)
    t = clock.t
    look = it.pose_to_publish(t + 30_000)  # within the buffer's 50 ms of extrapolation: the pose now
    assert look is not None and look.time_usec == t + 30_000 and look.extrapolated_usec == 30_000
    look = it.pose_to_publish(t + 120_000, after_usec=t - 20_000)  # telemetry 120 ms late: the pose at its time
    assert look is not None and look.time_usec == t and look.extrapolated_usec == 0
    assert it.pose_to_publish(t + 120_000, after_usec=t) is None  # already sent: time stamps must increase
    assert it.pose_to_publish(t + 310_000) is None  # older than max_telemetry_age_s: nothing


def test_a_burst_stops_with_statustext_naming_the_field_and_resumes() -> None:
    clock = FakeClock()
    it = filled_intake(clock, clock.t)
    for k in range(6):  # six wild positions in 0.2 s
        clock.t += 33_000
        it.on_position(PositionSample(clock.t, (300.0 + k, 0.0, -10.0), (0.0, 0.0, 0.0)))
        it.on_position(PositionSample(clock.t + 1000, (0.0, 0.0, -10.0), (0.0, 0.0, 0.0)))
        it.on_attitude(AttitudeSample(clock.t + 1000, (1.0, 0.0, 0.0, 0.0)))
    d = it.guard(clock.t + 2000)
    assert not d.send and d.texts == ((2, "TL STOP: bad LOCAL_POSITION_NED.x/y/z"),)
    assert not it.guard(clock.t + 3000).texts  # said once
    clock.t += 10_000
    it.on_attitude(AttitudeSample(clock.t, (math.nan, 0.0, 0.0, 1.0)))  # another field, the same episode
    assert not it.guard(clock.t).texts
    for _ in range(40):  # 1.3 s of good telemetry
        clock.t += 33_000
        it.on_position(PositionSample(clock.t, (0.0, 0.0, -10.0), (0.0, 0.0, 0.0)))
        it.on_attitude(AttitudeSample(clock.t, (1.0, 0.0, 0.0, 0.0)))
    d = it.guard(clock.t)
    assert d.send and d.inflation_6x6 is not None and d.texts == ((5, "TL telemetry trusted again"),)


def test_a_strangers_timesync_stops_until_the_autopilot_answers_and_a_rogue_is_reported_once() -> None:
    clock = FakeClock()
    it = filled_intake(clock, clock.t)
    t = clock.t
    suspect = LinkTrust((1, 1), t, t, {}, ((1, 99),), stranger_timesync_usec=t - 10, stranger_timesync_from=(1, 99),
                        timesync_usec=t - 5_000_000)
    d = it.guard(t, suspect)
    assert not d.send and (2, "TL STOP: TIMESYNC from 1/99") in d.texts
    assert (2, "TL rogue autopilot 1/99 ignored") in d.texts
    d = it.guard(t + 1000, suspect)
    assert not d.send and not d.texts
    cleared = LinkTrust((1, 1), t, t, {}, ((1, 99),), t - 10, (1, 99), timesync_usec=t + 2000)
    d = it.guard(t + 3000, cleared)
    assert d.send and d.inflation_6x6 is None and d.texts == ((5, "TL telemetry trusted again"),)


def test_random_datagrams_do_not_make_the_link_look_dead(mock: MockAutopilot) -> None:
    """The link is judged by what arrives from the autopilot: with 200 random datagrams/s mixed into its stream
    (from its own address, as a faulty radio or relay delivers them) its messages keep coming and
    ``last_heard_usec`` stays fresh."""
    rng = np.random.default_rng(5)
    junk = mock._sock  # the autopilot's socket (sendto is thread-safe)
    ages: list[float] = []
    stop = threading.Event()

    def spray() -> None:
        while not stop.is_set():
            buf = bytearray(os.urandom(int(rng.integers(8, 280))))
            buf[0] = 0xFD  # a MAVLink 2 start byte: the parser takes it for the start of a frame
            with contextlib.suppress(OSError):
                junk.sendto(bytes(buf), (mock.config.host, mock.config.port))
            time.sleep(0.005)

    async def main() -> None:
        async with MavsdkLink(link_config(mock)) as link:
            th = threading.Thread(target=spray, daemon=True)
            th.start()
            try:
                t0 = time.monotonic()
                while time.monotonic() - t0 < 3.0:
                    heard = link.trust().last_heard_usec
                    assert heard is not None
                    ages.append((monotonic_usec() - heard) / 1e6)
                    await asyncio.sleep(0.02)
            finally:
                stop.set()
                th.join(2.0)

    asyncio.run(asyncio.wait_for(main(), 30.0))
    assert len(ages) > 50 and max(ages) < 0.5  # health's telemetry_timeout_s; MAVSDK's heartbeat timeout is 3 s


def test_an_announced_reset_is_accepted_and_transforms_see_only_accepted_samples() -> None:
    clock = FakeClock()
    seen: list[PositionSample] = []
    raising_usec = clock.t + 30 * 33_000 + 99

    def transform(s: PositionSample) -> PositionSample:  # stands for the runner's GNSS anchor
        if s.time_usec == raising_usec:
            raise ValidationError("anchor: cannot take this one")
        seen.append(s)
        return s

    it = TelemetryIntake(TelemetryBuffer(), PositionSmoother(), TelemetryGateConfig(), clock=clock,
                         position_transform=transform)
    t = clock.t
    for k in range(30):
        it.on_position(PositionSample(t + k * 33_000, (0.0, 0.0, -10.0), (0.0, 0.0, 0.0)))
    t += 30 * 33_000
    assert not it.on_position(PositionSample(t, (955.0, 0.0, -10.0), (-1403.0, 0.0, 0.0)))
    assert all(s.pos_ned_m[0] == 0.0 for s in seen) and len(seen) == 30  # the junk never reached the transform
    assert not it.on_position(PositionSample(raising_usec, (0.0, 0.0, -10.0), (0.0, 0.0, 0.0)))  # it raised: dropped
    # an EKF reset the autopilot announced (ODOMETRY reset_counter): the 6 m step is the new reference at once
    it.expect_step()
    assert it.on_position(PositionSample(t + 33_000, (6.0, 0.0, -10.0), (0.0, 0.0, 0.0)))
    assert it.on_position(PositionSample(t + 66_000, (6.0, 0.0, -10.0), (0.0, 0.0, 0.0)))
    assert it.smoother.resets == 1  # not blended in over tau_s: the smoother restarted at the step
    smoothed = it.smoother.position_ned_m
    assert smoothed is not None and smoothed[0] == pytest.approx(6.0)
    assert it.rejected == 2


def test_a_sample_older_than_the_newest_is_dropped_without_doubt_or_exception() -> None:
    """The clock mapping of the autopilot's stamps can step back a little when it re-learns after a stall (this once
    raised in the smoother and restarted the position stream five times in a loaded live flight)."""
    clock = FakeClock()
    it = filled_intake(clock, clock.t)
    t = clock.t
    assert not it.on_position(PositionSample(t - 30_000, (0.0, 0.0, -10.0), (0.0, 0.0, 0.0)))
    assert not it.on_attitude(AttitudeSample(t - 30_000, (1.0, 0.0, 0.0, 0.0)))
    assert it.out_of_order == {"position": 1, "attitude": 1} and it.rejected == 0
    assert it.on_position(PositionSample(t + 20_000, (0.0, 0.0, -10.0), (0.0, 0.0, 0.0)))
    assert it.guard(t + 20_000).reason == ""  # trusted: nothing was doubted
