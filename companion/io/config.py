"""The app's one configuration file (TOML), typed and validated once at start-up.

Every section maps onto the frozen config dataclass of the module it configures; a missing key keeps
that dataclass's documented default, an unknown or invalid key stops start-up with one line naming the file
and the key. Paths are relative to the config file. Sections::

    [connection]      companion.io.mavsdk_link.LinkConfig (MAVSDK URL, timeouts, rates)
    [camera]          intrinsics: calibration_file | hfov_deg | fx_px, fy_px, cx_px, cy_px (+ width_px, height_px)
    [camera.stream]   frame source: source (sitl | v4l2 | gstreamer | url | file), device, latency_usec
    [camera.mount]    extrinsic: offset_frd_m, pitch_deg, yaw_deg, roll_deg
    [turbine]         file = "turbine.toml" or the turbine table inline (see companion.io.turbine_file)
    [keyframes]       companion.core.keyframes.KeyframePolicy
    [search]          companion.core.search.SearchConfig
    [edges]           companion.core.edges.EdgeConfig (line refinement on the image's silhouettes; off by default)
    [graph]           companion.core.graph.GraphConfig
    [perception]      companion.app.perception.PerceptionConfig
    [output]          estimate message, rate, frame
    [filter]          companion.core.correction_filter.CorrectionFilterConfig
    [health]          companion.core.health.HealthConfig
    [smoother]        companion.core.telemetry_filter.SmootherConfig (GPS position + velocity)
    [telemetry]       companion.core.telemetry_gate.TelemetryGateConfig (airframe limits for telemetry plausibility)
    [anchor]          companion.core.gnss_anchor.AnchorConfig (telemetry without what the autopilot fused from us)
    [log]             session recording (MCAP): enabled, dir, + companion.io.mcap_log.RecorderConfig keys
    [origin]          companion.core.origin.OriginConfig (following the autopilot's EKF origin)
    [home]            optional: where the config expects the EKF origin (checked against the autopilot's)

See ``deploy/companion.example.toml`` for a real drone and ``sitl`` for the simulator's generated config.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path

from companion.core.camera import CameraIntrinsics
from companion.core.correction_filter import CorrectionFilterConfig
from companion.core.edges import EdgeConfig
from companion.core.frames import CameraMount, GeodeticPoint
from companion.core.gnss_anchor import AnchorConfig
from companion.core.graph import GraphConfig
from companion.core.health import HealthConfig
from companion.core.keyframes import KeyframePolicy
from companion.core.origin import OriginConfig, TurbineSite
from companion.core.search import SearchConfig
from companion.core.skeleton import TurbineModel
from companion.core.telemetry_filter import SmootherConfig
from companion.core.telemetry_gate import TelemetryGateConfig
from companion.errors import ConfigError, ValidationError
from companion.io.calibration import parse_camera_table
from companion.io.dataclass_table import parse_dataclass
from companion.io.frame_source import SourceKind
from companion.io.mavlink_gate import gate_applies, read_signing_key
from companion.io.mavsdk_link import LinkConfig
from companion.io.mcap_log import RecorderConfig
from companion.io.tomlfile import Table, read_toml
from companion.io.turbine_file import EXAMPLES, parse_turbine
from companion.perception.config import PerceptionConfig


@dataclass(frozen=True)
class StreamConfig:
    """Where frames come from; ``latency_usec`` is subtracted from arrival time (exposure + driver delay)."""

    source: SourceKind = SourceKind.V4L2
    device: str = "/dev/video0"
    latency_usec: int = 30000

    def __post_init__(self) -> None:
        if not 0 <= self.latency_usec <= 1_000_000:
            raise ValueError(f"latency_usec must be within [0, 1000000] µs, got {self.latency_usec}")


class OutputMode(Enum):
    VISION_POSITION_ESTIMATE = "vision_position_estimate"
    ODOMETRY = "odometry"


class OdometryFrame(Enum):
    """ODOMETRY's ``frame_id``. The app's poses are local NED, so ``local_ned`` (MAV_FRAME_LOCAL_NED) labels them as
    what they are, and it is what PX4 >= 1.14 fuses as NED (``mavlink_receiver.cpp`` handle_message_odometry:
    LOCAL_NED -> POSE_FRAME_NED). ``local_frd`` (MAV_FRAME_LOCAL_FRD): PX4 fuses it as a frame of unknown heading
    (EKF2 estimates the rotation); ArduPilot accepts ODOMETRY only in this frame (AP_VisualOdom). The deprecated
    MAV_FRAME_MOCAP_NED (14), whose position PX4 >= 1.14 drops, is refused."""

    LOCAL_NED = "local_ned"
    LOCAL_FRD = "local_frd"


@dataclass(frozen=True)
class OutputConfig:
    """Estimates to the autopilot: message, rate (PX4 wants 30-50 Hz) and ODOMETRY frame."""

    mode: OutputMode = OutputMode.VISION_POSITION_ESTIMATE
    rate_hz: float = 30.0
    odometry_frame: OdometryFrame = OdometryFrame.LOCAL_NED
    #: Do not publish a pose whose telemetry is older than this (s).
    max_telemetry_age_s: float = 0.3
    #: STATUSTEXT on health changes.
    status_text: bool = True

    def __post_init__(self) -> None:
        if not 1.0 <= self.rate_hz <= 200.0:
            raise ValueError(f"rate_hz must be within [1, 200], got {self.rate_hz}")
        if not 0.0 < self.max_telemetry_age_s <= 10.0:
            raise ValueError(f"max_telemetry_age_s must be within (0, 10] s, got {self.max_telemetry_age_s}")


@dataclass(frozen=True)
class LogConfig:
    """Session log: one MCAP file per run in ``dir`` (or exactly ``path`` if given)."""

    enabled: bool = True
    dir: Path = Path("logs")
    path: Path | None = None
    recorder: RecorderConfig = field(default_factory=RecorderConfig)


@dataclass(frozen=True)
class AppConfig:
    source: Path
    connection: LinkConfig
    camera: CameraIntrinsics
    stream: StreamConfig
    mount: CameraMount
    turbine: TurbineModel
    keyframes: KeyframePolicy
    search: SearchConfig
    graph: GraphConfig
    perception: PerceptionConfig
    output: OutputConfig
    filter: CorrectionFilterConfig
    health: HealthConfig
    log: LogConfig
    smoother: SmootherConfig = SmootherConfig()
    home: GeodeticPoint | None = None
    edges: EdgeConfig = EdgeConfig()
    anchor: AnchorConfig = AnchorConfig()
    telemetry: TelemetryGateConfig = TelemetryGateConfig()
    #: where the turbine's base is (geodetic, or local NED); ``turbine`` holds it about ``home`` (or, for a geodetic
    #: base loaded with ``origin_from_autopilot`` and no ``[home]``, at 0, 0, 0 until the autopilot's origin is known)
    site: TurbineSite | None = None
    origin: OriginConfig = OriginConfig()


_SECTIONS = {"connection", "camera", "turbine", "keyframes", "search", "graph", "perception", "output", "filter"}
_SECTIONS |= {"health", "log", "home", "smoother", "edges", "anchor", "telemetry", "origin"}


def load_config(path: str | Path, *, origin_from_autopilot: bool = False) -> AppConfig:
    """Load and validate the app config; ConfigError names the file and key at fault.

    ``origin_from_autopilot`` (``companion run``, ``companion check``): a geodetic turbine base needs no ``[home]``,
    since the app places it about the EKF origin the autopilot reports (:mod:`companion.app.origin_watch`); without
    it (offline tools) a geodetic base is converted about ``[home]``, which must then be given.
    """
    p = Path(path)
    root = Table(read_toml(p), str(p))
    base = p.resolve().parent
    home = None
    if root.has("home"):
        h = root.sub("home")
        home = GeodeticPoint(
            h.number("lat_deg", lo=-90, hi=90), h.number("lon_deg", lo=-180, hi=180), h.number("alt_m")
        )
        h.check_unknown()
    cam_t = root.sub("camera", required=True)
    stream = parse_dataclass(StreamConfig, cam_t.sub("stream"), base)
    mount_t = cam_t.sub("mount")
    mount = CameraMount(
        offset_frd_m=mount_t.vector("offset_frd_m", 3, CameraMount().offset_frd_m),  # type: ignore[arg-type]
        pitch_deg=mount_t.number("pitch_deg", 0.0, -90.0, 90.0),
        yaw_deg=mount_t.number("yaw_deg", 0.0, -180.0, 180.0),
        roll_deg=mount_t.number("roll_deg", 0.0, -180.0, 180.0),
    )
    mount_t.check_unknown()
    camera = parse_camera_table(cam_t, base)
    cam_t.check_unknown()
    turbine, site = _turbine(root.sub("turbine", required=True), base, home, origin_from_autopilot)
    log_t = root.sub("log")
    rec_t, own_t = log_t.split(set(RecorderConfig.__dataclass_fields__))
    recorder = parse_dataclass(RecorderConfig, rec_t, base)
    log_own = parse_dataclass(LogConfig, own_t, base)
    if log_own.enabled:
        _check_log_location(p, log_own)
    cfg = AppConfig(
        source=p,
        connection=parse_dataclass(LinkConfig, root.sub("connection"), base),
        camera=camera,
        stream=stream,
        mount=mount,
        turbine=turbine,
        keyframes=parse_dataclass(KeyframePolicy, root.sub("keyframes"), base),
        search=parse_dataclass(SearchConfig, root.sub("search"), base),
        graph=parse_dataclass(GraphConfig, root.sub("graph"), base),
        perception=parse_dataclass(PerceptionConfig, root.sub("perception"), base),
        output=parse_dataclass(OutputConfig, root.sub("output"), base),
        filter=parse_dataclass(CorrectionFilterConfig, root.sub("filter"), base),
        health=parse_dataclass(HealthConfig, root.sub("health"), base),
        log=LogConfig(log_own.enabled, log_own.dir, log_own.path, recorder),
        home=home,
        smoother=parse_dataclass(SmootherConfig, root.sub("smoother"), base),
        edges=parse_dataclass(EdgeConfig, root.sub("edges"), base),
        anchor=parse_dataclass(AnchorConfig, root.sub("anchor"), base),
        telemetry=parse_dataclass(TelemetryGateConfig, root.sub("telemetry"), base),
        site=site,
        origin=parse_dataclass(OriginConfig, root.sub("origin"), base),
    )
    if cfg.connection.gate.signing_key_file is not None:  # a missing or malformed key: found now, not in flight
        read_signing_key(cfg.connection.gate.signing_key_file)
    out = cfg.output
    if (out.mode is OutputMode.ODOMETRY and out.odometry_frame is OdometryFrame.LOCAL_NED
            and not gate_applies(cfg.connection.url, cfg.connection.gate)):
        raise ConfigError(f"{p}: output.odometry_frame: \"local_ned\" needs a udp, tcp or serial connection.url with "
                          "[connection.gate] enabled (MAVSDK alone cannot label ODOMETRY LOCAL_NED); use "
                          "mode = \"vision_position_estimate\" or odometry_frame = \"local_frd\"")
    unknown = sorted(set(root.keys()) - _SECTIONS)
    if unknown:
        raise ConfigError(f"{p}: {unknown[0]}: unknown section")
    return cfg


def _check_log_location(p: Path, log: LogConfig) -> None:
    """The log folder must be a folder (or not exist yet): found here, not as a traceback at start-up."""
    folder, key = (log.path.parent, "log.path") if log.path is not None else (log.dir, "log.dir")
    for d in (folder, *folder.parents):
        if d.exists():
            if not d.is_dir():
                raise ConfigError(f"{p}: {key}: {d} exists and is not a folder")
            break
    if log.path is not None and log.path.is_dir():
        raise ConfigError(f"{p}: log.path: {log.path} is a folder, expected a file name")


def _turbine(t: Table, base: Path, home: GeodeticPoint | None,
             origin_from_autopilot: bool) -> tuple[TurbineModel, TurbineSite]:
    if t.has("file"):
        f = Path(t.get("file", str))
        t.check_unknown()
        p = EXAMPLES[str(f)] if str(f) in EXAMPLES else f if f.is_absolute() else base / f
        root = Table(read_toml(p), str(p))
        model, site = _turbine_table(root.sub("turbine", required=True), home, origin_from_autopilot)
        root.check_unknown()
        return model, site
    return _turbine_table(t, home, origin_from_autopilot)


def _turbine_table(t: Table, home: GeodeticPoint | None, origin_from_autopilot: bool) -> tuple[TurbineModel,
                                                                                               TurbineSite]:
    """The turbine and its site. A geodetic base without ``[home]`` (allowed with ``origin_from_autopilot``) is
    parsed about itself, i.e. at 0, 0, 0, until the app knows the autopilot's origin."""
    gp: GeodeticPoint | None = None
    if t.has("base_geodetic") and not t.has("base_ned_m"):
        g = t.sub("base_geodetic")
        try:
            gp = GeodeticPoint(g.number("lat_deg"), g.number("lon_deg"), g.number("alt_m"))
        except ValidationError as exc:
            raise t.error("base_geodetic", str(exc)) from None
    ref = home if home is not None or gp is None or not origin_from_autopilot else gp
    model = parse_turbine(t, ref)
    if gp is not None:
        return model, TurbineSite(base_geodetic=gp)
    return model, TurbineSite(base_ned_m=model.base_ned_m, reference=home)
