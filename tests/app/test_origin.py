"""The app follows the autopilot's EKF origin: real ``CompanionApp`` (publish loop, OriginWatch, telemetry intake,
publisher, STATUSTEXT) over real MAVSDK and loopback UDP against the mock autopilot, whose origin moves in flight,
at a reboot and between two runs.

The one stand-in is the image side: ``LocalisationPipeline.process`` is replaced by a perfect vision that measures
the vehicle's true pose relative to the turbine and expresses it about the turbine base the app's pipeline holds,
which is exactly how a stale turbine placement (an old frame) would show in the estimates. Every estimate the mock
receives is compared with the truth in the frame that was in force at the time it is stamped with (within 55 ms after
a move also the frame before: the app cannot know of the move before the autopilot's next message, see GRACE_USEC):
a pose in an old frame is tens of metres off.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from companion.app.pipeline import KeyframeOutput, KeyframeTimings, LocalisationPipeline
from companion.app.runner import CompanionApp, RunStats
from companion.core.frames import GeodeticPoint, Pose, ned_to_geodetic, quat_wxyz_from_rotation, rotation_from_euler_rpy
from companion.core.origin import reexpress_ned_m
from companion.core.search import Correspondences
from companion.io.clock import monotonic_usec
from companion.io.config import load_config
from companion.io.frame_source import Frame
from sitl.mavlink_records import Px4FlightMode, VehicleState
from sitl.mock_autopilot import MockAutopilot, free_udp_port

HOME = GeodeticPoint(53.5506, 8.5867, 5.0)
TURBINE_HOME_NED = np.array([60.0, 20.0, 0.0])  # the tower base, about HOME (the simulator's world)
TURBINE_GEO = ned_to_geodetic(TURBINE_HOME_NED, HOME)
#: the vehicle's true pose (hover 60 m south of the tower, looking at it) and the autopilot's error on it
TRUE_POS = np.array([0.0, 20.0, -40.0])
R_TRUE = rotation_from_euler_rpy(0.0, 0.0, 0.0)
AP_ERROR = np.array([1.5, -1.0, 0.0])
STATE = VehicleState(TRUE_POS + AP_ERROR, np.zeros(3), quat_wxyz_from_rotation(R_TRUE), np.zeros(3),
                     np.array([0.0, 0.0, -9.80665]), armed=True, in_air=True, flight_mode=Px4FlightMode.POSCTL)
MOVED = ned_to_geodetic((25.0, -18.0, 0.0), HOME)  # an origin 31 m away
ELSEWHERE = ned_to_geodetic((-30.0, 25.0, 0.0), HOME)
TOL_M = 0.5  # the estimate vs the truth in its frame; an old frame is >= 30 m off


def write_config(tmp: Path, port: int, home: GeodeticPoint | None = None) -> Path:
    home_t = ("" if home is None else
              f"[home]\nlat_deg = {home.lat_deg!r}\nlon_deg = {home.lon_deg!r}\nalt_m = {home.alt_m!r}\n")
    p = tmp / "companion.toml"
    p.write_text(f"""{home_t}
[connection]
url = "udpin://127.0.0.1:{port}"
connect_timeout_s = 8.0
latency_usec = 0
[camera]
width_px = 640
height_px = 480
hfov_deg = 90.0
[camera.stream]
source = "sitl"
device = "tcp://127.0.0.1:{free_udp_port()}"
latency_usec = 0
[perception]
mode = "oracle"
[log]
enabled = false
[turbine]
name = "t"
tower_height_m = 78.0
nacelle_yaw_deg = 180.0
blade_length_m = 45.0
[turbine.base_geodetic]
lat_deg = {TURBINE_GEO.lat_deg!r}
lon_deg = {TURBINE_GEO.lon_deg!r}
alt_m = {TURBINE_GEO.alt_m!r}
""")
    return p


def perfect_vision(
    self: LocalisationPipeline, frame: Frame, T_tel: Pose, gnss_fix_type: int | None = None
) -> KeyframeOutput:
    """The true pose relative to the turbine, placed about the turbine base this pipeline holds (the signature of
    ``LocalisationPipeline.process``)."""
    t = np.asarray(self.turbine.base_ned_m) + (TRUE_POS - TURBINE_HOME_NED)
    n = self.n_keyframes
    self.n_keyframes += 1
    z = np.zeros((7, 4, 4), np.float32)
    return KeyframeOutput(n, frame.time_usec, frame.seq, T_tel, T_tel, Pose(R_TRUE, t),
                          np.diag([0.02, 0.02, 0.02, 1e-5, 1e-5, 1e-5]), 20, 40, False, False, 0.4, z, z,
                          Correspondences.empty(), KeyframeTimings(0.0, 0.0, 0.0, 0.0))


@pytest.fixture(autouse=True)
def vision(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(LocalisationPipeline, "process", perfect_vision)


class Frames:
    """Camera frames at 5 Hz into the app's slot (their content is not looked at: the vision is perfect)."""

    def __init__(self) -> None:
        self.seq = 0

    async def run(self, app: CompanionApp) -> None:
        img = np.zeros((480, 640, 3), np.uint8)
        while True:
            self.seq += 1
            app.slot.put(Frame(monotonic_usec() - 60_000, self.seq, img))  # telemetry brackets it
            await asyncio.sleep(0.2)


def fly(config_path: Path, seconds: float, during: Callable[[float], None] = lambda _t: None) -> RunStats:
    """``CompanionApp`` for ``seconds`` of wall time from the link's coming up; ``during(elapsed_s)`` every 50 ms (in
    a thread)."""
    cfg = load_config(config_path, origin_from_autopilot=True)

    async def main() -> RunStats:
        app = CompanionApp(cfg)
        frames = asyncio.ensure_future(Frames().run(app))
        stop = threading.Event()

        def drive() -> None:
            t_up = time.monotonic() + 20.0
            while not app._connected and time.monotonic() < t_up:  # noqa: SLF001 - a bool read: the clock starts
                time.sleep(0.02)  # once the link is up (connecting takes seconds on a loaded machine)
            t0 = time.monotonic()
            while not stop.is_set() and (el := time.monotonic() - t0) < seconds:
                during(el)
                time.sleep(0.05)
            loop.call_soon_threadsafe(app.stop)

        loop = asyncio.get_running_loop()
        th = threading.Thread(target=drive, daemon=True)
        th.start()
        try:
            return await asyncio.wait_for(app.run(), seconds + 40.0)
        finally:
            stop.set()
            frames.cancel()

    return asyncio.run(main())


#: an estimate is built on the newest telemetry extrapolated by up to TelemetryBuffer's max_extrapolation_usec
#: (50 ms): one stamped that soon after a move may still be in the frame before it, built before the first message
#: in the new frame could arrive (the app cannot know sooner); 5 ms more for the stamp's mapping
GRACE_USEC = 55_000


class FrameLog:
    """When the mock's origin changed (mock clock = the host's monotonic clock, µs): the frame in force at t."""

    def __init__(self, first: GeodeticPoint | None) -> None:
        self.changes: list[tuple[int, GeodeticPoint | None]] = [(0, first)]

    def mark(self, origin: GeodeticPoint | None) -> None:
        self.changes.append((monotonic_usec(), origin))

    def allowed(self, t_usec: int) -> list[GeodeticPoint | None]:
        """The frames an estimate stamped ``t_usec`` may be in: the one in force, and within ``GRACE_USEC`` after a
        change (or 5 ms before it) the one before as well."""
        out = [self.changes[0][1]]
        for k, (t, o) in enumerate(self.changes[1:], 1):
            if t - 5_000 <= t_usec < t + GRACE_USEC:
                out = [self.changes[k - 1][1], o]
            elif t <= t_usec:
                out = [o]
        return out


def check_every_estimate_in_its_frame(mock: MockAutopilot, frames: FrameLog) -> dict[str, int]:
    """Each estimate agrees with the truth about the origin in force at its stamp; counts per origin."""
    per: dict[str, int] = {}
    for e in mock.estimates():
        options = [o for o in frames.allowed(e.synced_time_usec) if o is not None]
        assert options, f"estimate stamped {e.synced_time_usec} while the autopilot had no origin"
        errs = [float(np.linalg.norm(np.asarray(e.pos_m) - reexpress_ned_m(TRUE_POS, HOME, o))) for o in options]
        k = int(np.argmin(errs))
        assert errs[k] < TOL_M, (f"estimate {e.pos_m} is {errs[k]:.1f} m from the truth about origin {options[k]}: "
                                 f"an old frame (stamped {e.synced_time_usec}, arrived {e.arrival_time_usec}, "
                                 f"origin changes at {[t for t, _ in frames.changes[1:]]})")
        key = f"{options[k].lat_deg:.6f},{options[k].lon_deg:.6f}"
        per[key] = per.get(key, 0) + 1
    return per


def texts(mock: MockAutopilot) -> list[str]:
    return [t.text for t in mock.status_texts()]


def key(o: GeodeticPoint) -> str:
    return f"{o.lat_deg:.6f},{o.lon_deg:.6f}"


def test_the_app_follows_an_origin_moved_in_flight_and_at_a_reboot(tmp_path: Path, mock_factory) -> None:
    mock = mock_factory()
    frames = FrameLog(HOME)
    done: list[str] = []

    def during(el: float) -> None:
        if el > 4.0 and "move" not in done:  # an EKF origin reset in flight
            done.append("move")
            mock.set_origin(MOVED)
            frames.mark(MOVED)
        if el > 8.0 and "reboot" not in done:  # a reboot; the new origin is set 1 s after boot (its first fix)
            done.append("reboot")
            frames.mark(None)
            mock.reboot(1.5, ELSEWHERE, origin_delay_s=1.0)
        if "reboot" in done and "set" not in done and mock.origin is not None:
            done.append("set")
            frames.mark(ELSEWHERE)

    stats = fly(write_config(tmp_path, mock.config.port), 14.0, during)
    assert done == ["move", "reboot", "set"]
    per = check_every_estimate_in_its_frame(mock, frames)
    # it sent in each of the three frames: it followed each origin, never stayed in an old one
    assert per.get(key(HOME), 0) > 10 and per.get(key(MOVED), 0) > 10 and per.get(key(ELSEWHERE), 0) > 10, per
    said = texts(mock)
    assert any("EKF origin moved 30.8 m" in t for t in said), said
    assert any("autopilot rebooted" in t for t in said), said
    assert any("estimates paused until the EKF origin is confirmed" in t for t in said), said
    assert stats.keyframes > 20
    # the reset counter stepped at each new frame, so PX4 re-initialises its vision fusion instead of rejecting
    counters = sorted({e.reset_counter for e in mock.estimates()})
    assert len(counters) >= 3, counters


def test_a_new_origin_between_two_runs_places_the_turbine_about_it(tmp_path: Path, mock_factory) -> None:
    first = mock_factory()
    config = write_config(tmp_path, first.config.port, home=HOME)
    fly(config, 4.0)
    assert check_every_estimate_in_its_frame(first, FrameLog(HOME)).get(key(HOME), 0) > 10
    assert not any("[home]" in t for t in texts(first))  # [home] agrees with this boot's origin
    first.stop()
    # next boot: PX4 set its origin 31 m away; the config's [home] still says HOME
    second = mock_factory(origin=MOVED)
    fly(write_config(tmp_path, second.config.port, home=HOME), 4.0)
    per = check_every_estimate_in_its_frame(second, FrameLog(MOVED))
    assert per.get(key(MOVED), 0) > 10, per
    assert any("config [home] is 30.8 m from the autopilot's EKF origin" in t for t in texts(second)), texts(second)


def test_without_an_origin_nothing_is_sent(tmp_path: Path, mock_factory) -> None:
    mock = mock_factory(origin_delay_s=1e6)  # no GNSS fix, no origin, ever
    stats = fly(write_config(tmp_path, mock.config.port), 3.0)
    assert mock.received_counts().get("HEARTBEAT", 0) > 0  # the app was connected all along
    assert mock.estimates() == []
    assert stats.keyframes == 0  # frames came, but the turbine cannot be placed
    assert stats.frames > 0


def test_one_forged_origin_on_the_autopilots_path_moves_nothing(tmp_path: Path, mock_factory) -> None:
    """A GPS_GLOBAL_ORIGIN with the autopilot's own ids (a relay's garbage, a forger on its link) is asked about
    again; the autopilot's answer keeps the frame: the estimates pause for that round trip and stay right."""
    from pymavlink.dialects.v20 import common as mavlink2

    mock = mock_factory()
    far = ned_to_geodetic((400.0, 300.0, 0.0), HOME)

    class Forger:
        def __init__(self) -> None:
            self.mav = mavlink2.MAVLink(self, srcSystem=1, srcComponent=1)

        def write(self, buf: bytes) -> None:
            assert mock._sock is not None  # noqa: SLF001 - the autopilot's own address, as a relay would forward
            mock._sock.sendto(buf, (mock.config.host, mock.config.port))  # noqa: SLF001

    forger, sent = Forger(), []

    def during(el: float) -> None:
        if el > 3.0 and not sent:
            sent.append(el)
            forger.mav.send(forger.mav.gps_global_origin_encode(int(far.lat_deg * 1e7), int(far.lon_deg * 1e7),
                                                                5000, 0))

    stats = fly(write_config(tmp_path, mock.config.port), 6.0, during)
    assert sent
    per = check_every_estimate_in_its_frame(mock, FrameLog(HOME))  # the one frame, before and after
    assert per.get(key(HOME), 0) > 10 and set(per) == {key(HOME)}, per
    assert not any("moved" in t for t in texts(mock))
    assert stats.keyframes > 10
