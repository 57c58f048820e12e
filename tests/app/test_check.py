"""``companion check`` against the mock autopilot (real MAVSDK over loopback UDP) and a SITL camera stream (the
real frame protocol over TCP): it passes on a good set-up and names each broken item in one line."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from companion.app.check import CheckOptions, CheckReport, Level, run_check
from companion.app.check_params import ardupilot_items, px4_items
from companion.cli.main import main as companion_main
from companion.core.frames import GeodeticPoint, quat_wxyz_from_rotation, rotation_from_euler_rpy
from companion.io.frame_source import encode_frame_message
from companion.perception.config import DEFAULT_MODEL
from sitl.mavlink_records import Px4FlightMode, VehicleState
from sitl.mock_autopilot import (
    DEFAULT_PARAMS,
    WRONG_PARAMS,
    free_udp_port,
)

HOME = GeodeticPoint(53.5506, 8.5867, 5.0)
STATE = VehicleState(np.array([0.0, 20.0, -40.0]), np.zeros(3),
                     quat_wxyz_from_rotation(rotation_from_euler_rpy(0, 0, 0)), np.zeros(3),
                     np.array([0.0, 0.0, -9.80665]), armed=False, in_air=False, flight_mode=Px4FlightMode.POSCTL)
FAST = CheckOptions(frames=10, camera_timeout_s=3.0, listen_s=2.0)


class Camera:
    """The SITL camera stream (``tcp://``, companion.io.frame_source's protocol) at ``hz`` with ``size`` frames."""

    def __init__(self, size: tuple[int, int], hz: float = 15.0) -> None:
        self.srv = socket.create_server(("127.0.0.1", 0))
        self.port = int(self.srv.getsockname()[1])
        ok, jpeg = cv2.imencode(".jpg", np.full((size[1], size[0], 3), 128, np.uint8))
        assert ok
        self.jpeg, self.size, self.hz = jpeg.tobytes(), size, hz
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        self.srv.settimeout(0.2)
        while not self._stop.is_set():
            try:
                conn, _ = self.srv.accept()
            except TimeoutError:
                continue
            seq = 0
            with conn:
                while not self._stop.is_set():
                    msg = encode_frame_message(time.monotonic_ns() // 1000, seq, self.jpeg, *self.size, {})
                    try:
                        conn.sendall(msg)
                    except OSError:
                        break
                    seq += 1
                    time.sleep(1.0 / self.hz)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.srv.close()


@pytest.fixture
def camera_factory() -> Iterator[Callable[[tuple[int, int]], Camera]]:
    cams: list[Camera] = []

    def make(size: tuple[int, int]) -> Camera:
        cams.append(Camera(size))
        return cams[-1]

    yield make
    for c in cams:
        c.close()


def write_config(tmp: Path, ap_port: int, cam_port: int, mode: str = "oracle") -> Path:
    p = tmp / "companion.toml"
    p.write_text(f"""[home]
lat_deg = {HOME.lat_deg!r}
lon_deg = {HOME.lon_deg!r}
alt_m = {HOME.alt_m!r}
[connection]
url = "udpin://127.0.0.1:{ap_port}"
connect_timeout_s = 6.0
latency_usec = 0
[camera]
width_px = 640
height_px = 480
fx_px = 320.0
fy_px = 320.0
cx_px = 319.5
cy_px = 239.5
[camera.stream]
source = "sitl"
device = "tcp://127.0.0.1:{cam_port}"
latency_usec = 0
[perception]
mode = "{mode}"
backend = "torch"
[log]
enabled = false
[turbine]
name = "t"
tower_height_m = 78.0
nacelle_yaw_deg = 180.0
blade_length_m = 45.0
[turbine.base_geodetic]
lat_deg = 53.5511
lon_deg = 8.5870
alt_m = 5.0
""")
    return p


def lines(report: CheckReport, level: Level) -> dict[str, str]:
    return {i.name: i.detail for i in report.items if i.level is level}


@pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="the shipped model is not in this checkout")
def test_check_passes_against_the_mock(tmp_path: Path, mock_factory, camera_factory, capsys) -> None:
    ap, cam = mock_factory(), camera_factory((640, 480))
    cfg = write_config(tmp_path, ap.config.port, cam.port, mode="cnn")
    rc = companion_main(["check", "--config", str(cfg), "--frames", "10", "--listen-s", "2"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "READY: 0 fail" in out
    for name in ("config", "turbine", "calibration", "camera size", "camera", "model", "heartbeat", "EKF origin",
                 "[home]", "rate ATTITUDE_QUATERNION", "rate LOCAL_POSITION_NED", "TIMESYNC", "param EKF2_EV_CTRL",
                 "param EKF2_EV_DELAY"):
        assert f" {name} " in out, (name, out)
    assert "one inference" in out
    assert "PX4 autopilot 1/1" in out


def test_check_fails_with_a_clear_line_for_each_broken_item(tmp_path: Path, mock_factory, camera_factory) -> None:
    ap = mock_factory(origin_delay_s=1e6, params=dict(WRONG_PARAMS))  # no GNSS fix: no origin; wrong EKF2 params
    cam = camera_factory((800, 600))  # not the calibration's 640x480
    report = run_check(write_config(tmp_path, ap.config.port, cam.port), FAST)
    fails = lines(report, Level.FAIL)
    assert not report.ready
    assert set(fails) == {"camera size", "EKF origin", "param EKF2_EV_POS_X", "param EKF2_EV_DELAY"}, report.table()
    assert "frames are 800x600, the calibration is 640x480" in fails["camera size"]
    assert "no GPS_GLOBAL_ORIGIN" in fails["EKF origin"]
    assert fails["param EKF2_EV_POS_X"].startswith("0.12 m: must be 0")
    assert "250 ms" in fails["param EKF2_EV_DELAY"] and "EKF2_DELAY_MAX (200 ms)" in fails["param EKF2_EV_DELAY"]
    assert "oracle" in lines(report, Level.WARN)["model"]


def test_check_without_a_heartbeat_says_so(tmp_path: Path, camera_factory) -> None:
    cam = camera_factory((640, 480))
    nobody = free_udp_port()
    report = run_check(write_config(tmp_path, nobody, cam.port),
                       CheckOptions(frames=5, listen_s=1.0, connect_timeout_s=1.5, model=False))
    fails = lines(report, Level.FAIL)
    assert set(fails) == {"heartbeat"}, report.table()
    assert f"no autopilot heard on udpin://127.0.0.1:{nobody} within 1.5 s" in fails["heartbeat"]
    assert lines(report, Level.OK)["camera size"] == "640x480, as calibrated"


def test_a_bad_config_is_one_line(tmp_path: Path) -> None:
    cfg = write_config(tmp_path, 14540, 5600)
    cfg.write_text(cfg.read_text().replace("fx_px = 320.0", "fx_px = -3.0"))
    report = run_check(cfg, FAST)
    assert [(i.name, i.level) for i in report.items] == [("config", Level.FAIL)]
    assert "fx_px" in report.items[0].detail and "\n" not in report.items[0].detail


def test_px4_defaults_pass_and_profile_a_warns() -> None:
    good = {k: float(v) for k, (v, _) in DEFAULT_PARAMS.items()}
    assert all(i.level is Level.OK for i in px4_items(good)), px4_items(good)
    a = {i.name: i for i in px4_items({**good, "EKF2_EV_CTRL": 0.0})}
    assert a["param EKF2_EV_CTRL"].level is Level.WARN and "profile A" in a["param EKF2_EV_CTRL"].detail
    nothing = {i.name: i for i in px4_items({**good, "EKF2_EV_CTRL": 0.0, "EKF2_GPS_CTRL": 6.0})}
    assert nothing["param EKF2_GPS_CTRL"].level is Level.FAIL
    unread = {i.name: i for i in px4_items({})}
    assert unread["param EKF2_EV_CTRL"].level is Level.WARN and "not read" in unread["param EKF2_EV_CTRL"].detail


def test_ardupilot_viso_rules() -> None:
    good = {"VISO_TYPE": 1.0, "VISO_POS_X": 0.0, "VISO_POS_Y": 0.0, "VISO_POS_Z": 0.0, "VISO_ORIENT": 0.0,
            "VISO_SCALE": 1.0, "VISO_DELAY_MS": 20.0, "VISO_POS_M_NSE": 0.2, "VISO_YAW_M_NSE": 0.05}
    assert all(i.level is Level.OK for i in ardupilot_items(good))
    bad = {i.name: i.level for i in ardupilot_items({**good, "VISO_TYPE": 3.0, "VISO_POS_X": 0.1})}
    assert bad["param VISO_TYPE"] is Level.FAIL and bad["param VISO_POS_X"] is Level.FAIL
