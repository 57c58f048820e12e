"""The app config: the SITL-generated file loads; bad values stop start-up with one line naming the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from companion.app.perception import PerceptionMode
from companion.errors import ConfigError
from companion.io.config import OutputMode, load_config
from companion.io.frame_source import SourceKind

GOOD = """
[connection]
url = "udpin://127.0.0.1:14540"
[camera]
width_px = 640
height_px = 480
hfov_deg = 90.0
[camera.stream]
source = "sitl"
device = "tcp://127.0.0.1:5600"
[camera.mount]
pitch_deg = 15.0
[turbine]
file = "onshore"
[output]
rate_hz = 40.0
[search]
point_radius_px = 15.0
[graph]
line_residual = "point_to_line"
[edges]
enabled = true
margin_px = 3.0
"""


def _write(tmp: Path, text: str) -> Path:
    p = tmp / "companion.toml"
    p.write_text(text)
    return p


def test_good_config(tmp_path: Path):
    cfg = load_config(_write(tmp_path, GOOD))
    assert cfg.stream.source is SourceKind.SITL
    assert cfg.output.rate_hz == 40.0 and cfg.output.mode is OutputMode.VISION_POSITION_ESTIMATE
    assert cfg.mount.pitch_deg == 15.0
    assert cfg.turbine.tower_height_m == 78.0
    assert cfg.search.point_radius_px == 15.0 and cfg.search.s_tower == 30  # default kept
    assert cfg.graph.line_residual.value == "point_to_line"
    assert cfg.perception.mode is PerceptionMode.CNN  # the default is never the oracle
    assert cfg.edges.enabled and cfg.edges.margin_px == 3.0 and cfg.edges.min_line_samples == 4


def test_edge_refinement_is_on_unless_switched_off(tmp_path: Path):
    assert load_config(_write(tmp_path, GOOD.replace("enabled = true\n", ""))).edges.enabled
    assert not load_config(_write(tmp_path, GOOD.replace("enabled = true\n", "enabled = false\n"))).edges.enabled


def test_optional_settings_are_switched_off_with_none(tmp_path: Path):
    cfg = load_config(_write(tmp_path, GOOD))
    assert cfg.graph.drift_rate_sigma_m_per_s_sqrt_s is None and cfg.graph.tilt_sigma_rad == 0.01  # drift: off
    off = GOOD.replace("[graph]\n", '[graph]\ndrift_rate_sigma_m_per_s_sqrt_s = "none"\ntilt_sigma_rad = "none"\n')
    cfg = load_config(_write(tmp_path, off))
    assert cfg.graph.drift_rate_sigma_m_per_s_sqrt_s is None and cfg.graph.tilt_sigma_rad is None
    with pytest.raises(ConfigError, match="graph.drift_rate_sigma_m_per_s_sqrt_s: expected"):
        load_config(_write(tmp_path, GOOD.replace("[graph]\n", '[graph]\ndrift_rate_sigma_m_per_s_sqrt_s = "off"\n')))


@pytest.mark.parametrize(
    "change,match",
    [
        (("rate_hz = 40.0", "rate_hz = 400.0"), r"\[output\].*rate_hz"),
        (("rate_hz = 40.0", "rate_hz = 'fast'"), "output.rate_hz: expected"),
        (("point_radius_px = 15.0", "point_radius_px = 15.0\ntypo_key = 1"), "search.typo_key: unknown key"),
        (('source = "sitl"', 'source = "webcam"'), "camera.stream.source: must be one of"),
        (('line_residual = "point_to_line"', 'line_residual = "diagonal"'), "graph.line_residual"),
        (("pitch_deg = 15.0", "pitch_deg = 120.0"), "camera.mount.pitch_deg"),
        (('file = "onshore"', 'file = "missing.toml"'), "missing.toml: file not found"),
        (("[output]", "[outptu]"), "outptu: unknown section"),
        (("margin_px = 3.0", "margin_px = 0.0"), "edges margin_px must be within"),
        (("point_radius_px = 15.0", "point_radius_px = 15.0\nocclusion_margin_px = -1.0"), "occlusion_margin_px"),
        (("point_radius_px = 15.0", "point_radius_px = 15.0\nocclusion = 'yes'"), "search.occlusion: must be one of"),
        (("[output]", "[filter]\ncarry_over_loss_s = -5.0\n\n[output]"), "carry_over_loss_s must be >= 0"),
        (("[output]", "[filter]\npersistent_sigma_yaw_deg = nan\n\n[output]"), "filter.persistent_sigma_yaw_deg: must"),
        (('url = "udpin://127.0.0.1:14540"', 'url = "bluetooth://x"'), r"companion.toml: \[connection\] .*url"),
        (('url = "udpin://127.0.0.1:14540"', 'url = "udpin://127.0.0.1:14540"\n[connection.gate]\n'
          'signing_key_file = "nope.key"'), "nope.key: signing key file not found"),
        (('url = "udpin://127.0.0.1:14540"', 'url = "udpin://127.0.0.1:14540"\n[connection.gate]\n'
          'peer_timeout_s = 0.0'), r"\[connection.gate\] gate.peer_timeout_s"),
        (('device = "tcp://127.0.0.1:5600"', 'device = "tcp://127.0.0.1:5600"\nlatency_usec = -5'),
         r"\[camera.stream\] latency_usec must be within"),
        (("rate_hz = 40.0", "rate_hz = 40.0\nmax_telemetry_age_s = -1.0"), "max_telemetry_age_s must be within"),
        (("[output]", "[telemetry]\nmax_speed_m_s = 0.0\n\n[output]"), r"\[telemetry\] telemetry max_speed_m_s must"),
        (("[output]", "[telemetry]\nmax_sped_m_s = 5.0\n\n[output]"), "max_sped_m_s"),
        (('url = "udpin://127.0.0.1:14540"', 'url = "udpin://127.0.0.1:14540"\nautopilot_component_id = 300'),
         "autopilot_component_id must be within 0..255"),
        (("hfov_deg = 90.0", "fx_px = 320.0\nfy_px = 320.0\ncx_px = -1e9\ncy_px = 240.0"),
         "principal point .* lies outside the 640x480 image"),
        (("hfov_deg = 90.0", "fx_px = 320.0\nfy_px = 320.0\ncx_px = 320.0\ncy_px = 240.0\n"
          "dist = [1e300, 0.0, 0.0, 0.0, 0.0]"), "distortion coefficient 1e\\+300 is implausible"),
    ],
)
def test_bad_values_name_file_and_key(tmp_path: Path, change: tuple[str, str], match: str):
    p = _write(tmp_path, GOOD.replace(*change))
    with pytest.raises(ConfigError, match=match) as ei:
        load_config(p)
    assert "\n" not in str(ei.value)


def test_a_fixed_lag_graph_takes_a_surveyed_nacelle_yaw(tmp_path: Path):
    # the fixed-lag smoother keeps the nacelle yaw state in its window (tests/core/test_graph_nacelle.py)
    lag = GOOD.replace("[graph]\n", "[graph]\nfixed_lag_s = 60.0\n")
    g = load_config(_write(tmp_path, lag)).graph
    assert g.fixed_lag_s == 60.0 and g.nacelle_yaw_state and g.nacelle_yaw_sigma_deg is not None
    exact = lag.replace("[graph]\n", '[graph]\nnacelle_yaw_sigma_deg = "none"\n')
    assert load_config(_write(tmp_path, exact)).graph.nacelle_yaw_sigma_deg is None


def test_missing_required_section(tmp_path: Path):
    with pytest.raises(ConfigError, match="camera: missing table"):
        load_config(_write(tmp_path, "[turbine]\nfile = 'onshore'\n"))


def test_shipped_sitl_example_loads():
    cfg = load_config(Path(__file__).resolve().parents[2] / "deploy" / "companion.sitl.toml")
    assert cfg.stream.source is SourceKind.SITL and cfg.perception.mode is PerceptionMode.CNN
    assert cfg.perception.model.name == "skeleton_cnn_v4.pt"


def test_odometry_local_ned_needs_the_gate(tmp_path: Path):
    base = (Path(__file__).resolve().parents[2] / "deploy" / "companion.sitl.toml").read_text()
    odo = base.replace('mode = "cnn"', 'mode = "cnn"\n[output]\nmode = "odometry"')
    assert load_config(_write(tmp_path, odo)).output.odometry_frame.value == "local_ned"  # udpin: fine
    serial = odo.replace('url = "udpin://127.0.0.1:14540"', 'url = "serial:///dev/ttyUSB0:921600"')
    assert load_config(_write(tmp_path, serial)).output.odometry_frame.value == "local_ned"  # the gate owns the line
    tcp = odo.replace('url = "udpin://127.0.0.1:14540"', 'url = "tcpout://127.0.0.1:5760"')
    assert load_config(_write(tmp_path, tcp)).output.odometry_frame.value == "local_ned"  # the gate owns TCP too
    bare = odo.replace("latency_usec = 0\n", "latency_usec = 0\n[connection.gate]\nenabled = false\n", 1)
    with pytest.raises(ConfigError, match="odometry_frame: \"local_ned\" needs a udp, tcp or serial"):
        load_config(_write(tmp_path, bare))
    frd = bare.replace('mode = "odometry"', 'mode = "odometry"\nodometry_frame = "local_frd"')
    assert load_config(_write(tmp_path, frd)).output.odometry_frame.value == "local_frd"
    with pytest.raises(ConfigError, match="mocap_ned"):  # PX4 >= 1.14 drops its position: no longer offered
        load_config(_write(tmp_path, odo.replace('mode = "odometry"',
                                                 'mode = "odometry"\nodometry_frame = "mocap_ned"')))
    (tmp_path / "k.hex").write_text("ab" * 32)  # relative to the config file
    gated = base.replace("latency_usec = 0\n", "latency_usec = 0\n[connection.gate]\nsigning_key_file = \"k.hex\"\n", 1)
    assert load_config(_write(tmp_path, gated)).connection.gate.signing_key_file == tmp_path / "k.hex"
