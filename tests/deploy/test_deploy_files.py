"""The files in deploy/: the example config loads and keeps the defaults it claims, the calibration and turbine
files load, the systemd unit stops the app cleanly, and every autopilot parameter or MAVLink name in the docs is
one we know (so a typo such as EKF2_EV_CRTL is caught when someone edits them)."""

from __future__ import annotations

import dataclasses
import re
import tomllib
from pathlib import Path

import numpy as np
import pytest

from companion.app.perception import PerceptionConfig, PerceptionMode
from companion.core.correction_filter import CorrectionFilterConfig
from companion.core.edges import EdgeConfig
from companion.core.frames import CameraMount, GeodeticPoint, geodetic_to_ned
from companion.core.gnss_anchor import AnchorConfig
from companion.core.graph import GraphConfig
from companion.core.health import HealthConfig
from companion.core.keyframes import KeyframePolicy
from companion.core.origin import OriginConfig
from companion.core.search import SearchConfig
from companion.core.telemetry_filter import SmootherConfig
from companion.core.telemetry_gate import TelemetryGateConfig
from companion.errors import ConfigError
from companion.io.calibration import load_opencv_calibration
from companion.io.config import (
    AppConfig,
    LogConfig,
    OutputConfig,
    OutputMode,
    StreamConfig,
    load_config,
)
from companion.io.frame_source import SourceKind
from companion.io.mavlink_gate import GateConfig
from companion.io.mavsdk_link import LinkConfig, TelemetryRates
from companion.io.mcap_log import RecorderConfig
from companion.io.turbine_file import load_turbine

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
CONFIG = DEPLOY / "companion.example.toml"
TURBINE = DEPLOY / "turbine.example.toml"
CAMERA = DEPLOY / "camera.example.yaml"
SERVICE = DEPLOY / "turbine-loc.service"
DOCS = sorted(DEPLOY.glob("*.md"))

# ---- names the docs may use (full-match regexes) ---------------------------------------------------------
PX4_PARAMS = [
    r"EKF2_EV_CTRL", r"EKF2_EV_DELAY", r"EKF2_EV_NOISE_MD", r"EKF2_EVP_NOISE", r"EKF2_EVA_NOISE",
    r"EKF2_EVP_GATE", r"EKF2_EV_QMIN", r"EKF2_EV_POS_[XYZ]", r"EKF2_IMU_POS_[XYZ*]", r"EKF2_GPS_CTRL",
    r"EKF2_GPS_P_NOISE", r"EKF2_HGT_REF", r"EKF2_DELAY_MAX", r"EKF2_AID_MASK", r"EKF2_HGT_MODE",
    r"MAV_[0-2]_(CONFIG|MODE|RATE|FORWARD|FLOW_CTRL)", r"MAV_ODOM_LP", r"SER_TEL[1-4]_BAUD", r"SDLOG_PROFILE",
]
ARDUPILOT_PARAMS = [
    r"VISO_(TYPE|POS_[XYZ]|ORIENT|SCALE|DELAY_MS|POS_M_NSE|YAW_M_NSE|VEL_M_NSE|QUAL_MIN)",
    r"EK3_SRC[1-3]_(POSXY|VELXY|POSZ|VELZ|YAW)", r"EK3_SRC_OPTIONS", r"SERIAL[1-8]_(PROTOCOL|BAUD)",
    r"BRD_SER[1-8]_RTSCTS", r"RC([1-9]|1[0-6])_OPTION", r"ARMING_CHECK",
]
MAVLINK_NAMES = [
    r"VISION_POSITION_ESTIMATE", r"VISION_SPEED_ESTIMATE", r"VISION_POSITION_DELTA", r"ATTITUDE_QUATERNION",
    r"LOCAL_POSITION_NED", r"ESTIMATOR_STATUS", r"GPS_GLOBAL_ORIGIN", r"(MAV_CMD_)?SET_MESSAGE_INTERVAL",
    r"GPS_RAW_INT", r"HIGHRES_IMU", r"HOME_POSITION", r"EXTENDED_SYS_STATE",
    r"MAV_FRAME_(LOCAL_FRD|BODY_FRD|MOCAP_NED|LOCAL_NED)",
    r"(LOCAL|MOCAP)_(NED|ENU|FRD|FLU)", r"POSE_FRAME_(NED|FRD)", r"AUTOPILOT_VERSION", r"MAV_CMD_REQUEST_MESSAGE",
    r"SETUP_SIGNING",
]
OTHER_NAMES = [  # code identifiers quoted in the docs, not parameters
    r"EV_MAX_INTERVAL", r"CAP_V4L2", r"CAP_PROP_FPS", r"IMREAD_GRAYSCALE", r"TERM_CRITERIA_(EPS|MAX_ITER)",
    r"SQUARE_M", r"COMPANION_COMPUTER", r"OMP_NUM_THREADS",
    # systemd (turbine-loc.service, COMPANION_COMPUTER.md): the notify protocol, the journal, socket families
    r"NOTIFY_SOCKET", r"WATCHDOG_(USEC|PID)", r"JOURNAL_STREAM", r"AF_(UNIX|INET6?|NETLINK)",
]
KNOWN = [re.compile(p) for p in PX4_PARAMS + ARDUPILOT_PARAMS + MAVLINK_NAMES + OTHER_NAMES]
#: An upper-case identifier with at least one underscore (``EKF2_IMU_POS_*`` included).
NAME_RE = re.compile(r"(?<![A-Za-z0-9_])[A-Z][A-Z0-9]*(?:_(?:[A-Z0-9]+|\*))+(?![A-Za-z0-9_])")


@pytest.fixture(scope="module")
def cfg() -> AppConfig:
    return load_config(CONFIG)


def test_example_config_has_the_documented_site_values(cfg: AppConfig) -> None:
    assert cfg.connection.url == "serial:///dev/pixhawk:921600"
    assert cfg.stream.source is SourceKind.V4L2 and cfg.stream.device == "/dev/video0"
    assert cfg.stream.latency_usec == 30000
    assert cfg.mount == CameraMount(offset_frd_m=(0.12, 0.0, 0.06), pitch_deg=10.0)
    assert cfg.camera == load_opencv_calibration(CAMERA)
    assert cfg.perception.mode is PerceptionMode.CNN  # oracle never flies
    assert cfg.perception.model == Path("/opt/turbine-loc/models/skeleton_cnn_v4.pt")
    assert cfg.output.mode is OutputMode.VISION_POSITION_ESTIMATE and cfg.output.rate_hz == 30.0
    assert cfg.log.enabled and cfg.log.dir == Path("/var/lib/turbine-loc/logs")
    assert cfg.home == GeodeticPoint(53.450750, 8.122620, 45.30)
    # the turbine file is referenced relative to the config, its geodetic base converted about [home]
    assert cfg.turbine == load_turbine(TURBINE, cfg.home)
    assert cfg.turbine.name == "example-site-T07"
    base = geodetic_to_ned(GeodeticPoint(53.451230, 8.123870, 46.10), cfg.home)
    np.testing.assert_allclose(cfg.turbine.base_ned_m, base, atol=1e-6)
    assert 10.0 < float(np.hypot(base[0], base[1])) < 500.0  # a plausible take-off distance


# section -> (the loaded config object, the dataclass whose defaults the file claims to show)
def _sections(cfg: AppConfig) -> dict[str, tuple[object, object]]:
    return {
        "connection": (cfg.connection, LinkConfig()),
        "connection.rates": (cfg.connection.rates, TelemetryRates()),
        "connection.gate": (cfg.connection.gate, GateConfig()),
        "camera.stream": (cfg.stream, StreamConfig()),
        "camera.mount": (cfg.mount, CameraMount()),
        "keyframes": (cfg.keyframes, KeyframePolicy()),
        "search": (cfg.search, SearchConfig()),
        "edges": (cfg.edges, EdgeConfig()),
        "graph": (cfg.graph, GraphConfig()),
        "perception": (cfg.perception, PerceptionConfig()),
        "output": (cfg.output, OutputConfig()),
        "filter": (cfg.filter, CorrectionFilterConfig()),
        "smoother": (cfg.smoother, SmootherConfig()),
        "telemetry": (cfg.telemetry, TelemetryGateConfig()),
        "anchor": (cfg.anchor, AnchorConfig()),
        "health": (cfg.health, HealthConfig()),
        "log": (cfg.log, LogConfig()),
        "log.recorder": (cfg.log.recorder, RecorderConfig()),
        "origin": (cfg.origin, OriginConfig()),
    }


def _keys_with_markers(text: str) -> dict[tuple[str, str], bool]:
    """(section, key) -> whether its line says EXAMPLE / "not the default"."""
    out: dict[tuple[str, str], bool] = {}
    section = ""
    for line in text.splitlines():
        s = line.strip()
        if m := re.fullmatch(r"\[([a-z_.]+)\]", s):
            section = m.group(1)
        elif m := re.match(r"([a-z_0-9]+)\s*=", s):
            out[(section, m.group(1))] = "EXAMPLE" in s or "not the default" in s
    return out


def test_example_config_shows_true_defaults(cfg: AppConfig) -> None:
    """Every key not marked EXAMPLE / "not the default" must equal the dataclass default it claims to show."""
    sections = _sections(cfg)
    recorder_keys = {f.name for f in dataclasses.fields(RecorderConfig)}
    checked = 0
    for (section, key), marked in _keys_with_markers(CONFIG.read_text()).items():
        if marked or section in ("home", "camera", "turbine"):
            continue
        if section == "log" and key in recorder_keys:
            section = "log.recorder"
        loaded, default = sections[section]
        assert getattr(loaded, key) == getattr(default, key), f"[{section}] {key} is not the default"
        checked += 1
    assert checked > 50


#: config keys the example leaves out on purpose (solver and encoder internals, the network's input size, the
#: exact log path): a new key of a section above must be listed in the example (or commented out, "# key = ...")
#: or named here
UNLISTED = {
    "keyframes": {"min_contrast"},
    "edges": {"min_width_px", "max_width_px", "blur_sigma_px", "step_px", "consistency_px", "min_line_samples"},
    "graph": {"robust_k", "local_association_iterations", "reassociation_iterations", "min_line_search_angle_deg",
              "max_image_condition", "min_depth_m", "relinearize_threshold_rad", "relinearize_threshold_m",
              "relinearize_skip", "relinearize_window_keyframes", "fixed_lag_keyframes", "batch_max_iterations",
              "batch_relative_error_tol"},
    "perception": {"heatmap_width_px", "heatmap_height_px"},
    "log": {"path"},
    "log.recorder": {"chunk_size_bytes", "queue_max_messages", "queue_max_bytes", "image_format",
                     "heatmap_decimation", "heatmap_format", "display_frame"},
}


def test_example_config_lists_every_key(cfg: AppConfig) -> None:
    """Every field of each section's dataclass is in the example with its default, or in UNLISTED."""
    text = CONFIG.read_text()
    listed: dict[str, set[str]] = {}
    for section, key in _keys_with_markers(text):
        listed.setdefault(section, set()).add(key)
    commented = set(re.findall(r"^#\s*([a-z_0-9]+)\s*=", text, re.M))
    missing = []
    for section, (_, default) in _sections(cfg).items():
        in_file = listed.get("log" if section == "log.recorder" else section, set()) | commented
        for f in dataclasses.fields(default):  # type: ignore[arg-type]
            if dataclasses.is_dataclass(getattr(default, f.name)):
                continue  # a sub-table ([connection.rates] ...), checked as its own section
            if f.name not in in_file | UNLISTED.get(section, set()):
                missing.append(f"[{section}] {f.name}")
    assert not missing, "keys missing from deploy/companion.example.toml: " + ", ".join(missing)


def test_every_config_key_is_in_the_parsed_file() -> None:
    """The line scanner above sees every key tomllib sees (so no key escapes the defaults check)."""
    data = tomllib.loads(CONFIG.read_text())
    scanned = set(_keys_with_markers(CONFIG.read_text()))

    def walk(t: dict, prefix: str) -> set[tuple[str, str]]:
        keys: set[tuple[str, str]] = set()
        for k, v in t.items():
            if isinstance(v, dict):
                keys |= walk(v, f"{prefix}.{k}" if prefix else k)
            else:
                keys.add((prefix, k))
        return keys

    assert walk(data, "") == scanned


def test_calibration_file_loads() -> None:
    cam = load_opencv_calibration(CAMERA)
    assert (cam.width_px, cam.height_px) == (1280, 720)
    assert 700.0 < cam.fx_px < 800.0 and abs(cam.fx_px - cam.fy_px) < 5.0
    assert abs(cam.cx_px - 639.5) < 10.0 and abs(cam.cy_px - 359.5) < 10.0
    assert len(cam.dist) == 5


def test_turbine_file_needs_home() -> None:
    with pytest.raises(ConfigError, match="base_geodetic"):
        load_turbine(TURBINE)


def _unit(text: str) -> dict[str, list[str]]:
    keys: dict[str, list[str]] = {}
    for line in text.splitlines():
        s = line.strip()
        if s and not s.startswith(("#", "[")) and "=" in s:
            k, v = s.split("=", 1)
            keys.setdefault(k.strip(), []).append(v.strip())
    return keys


def test_service_unit_runs_and_stops_the_app_cleanly() -> None:
    unit = _unit(SERVICE.read_text())
    (exec_start,) = unit["ExecStart"]
    assert re.search(r"/companion run --config /etc/turbine-loc/companion\.toml$", exec_start)
    assert unit["KillSignal"] == ["SIGINT"]
    assert float(unit["TimeoutStopSec"][0]) >= 5.0
    assert unit["Restart"] == ["on-failure"]
    assert unit["User"] != ["root"] and unit["User"]
    assert unit["StandardOutput"] == ["journal"] and unit["StandardError"] == ["journal"]


def test_docs_use_known_parameter_and_message_names() -> None:
    unknown: list[str] = []
    for f in [*DOCS, CONFIG, SERVICE]:
        for name in NAME_RE.findall(f.read_text()):
            if not any(p.fullmatch(name) for p in KNOWN):
                unknown.append(f"{f.name}: {name}")
    assert not unknown, "unknown names (typo? else add them to the lists in this test): " + ", ".join(unknown)


@pytest.mark.parametrize(
    ("doc", "names"),
    [
        ("PX4.md", ["EKF2_EV_CTRL", "EKF2_EV_DELAY", "EKF2_EV_NOISE_MD", "EKF2_HGT_REF", "EKF2_GPS_CTRL",
                    "EKF2_EV_POS_X", "MAV_1_CONFIG", "MAV_1_MODE", "MAV_ODOM_LP", "EKF2_AID_MASK"]),
        ("ArduPilot.md", ["VISO_TYPE", "VISO_POS_X", "VISO_DELAY_MS", "EK3_SRC1_POSXY", "EK3_SRC2_YAW",
                          "RC7_OPTION", "VISION_POSITION_ESTIMATE"]),
    ],
)
def test_docs_cover_the_required_parameters(doc: str, names: list[str]) -> None:
    text = (DEPLOY / doc).read_text()
    assert [n for n in names if n not in text] == []


def test_doc_links_resolve() -> None:
    for f in DOCS:
        for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", f.read_text()):
            if "://" not in target:
                assert (f.parent / target).exists(), f"{f.name}: broken link {target}"
