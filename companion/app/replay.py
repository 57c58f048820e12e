"""``companion replay``: re-run the localisation pipeline on a recorded session, on simulated time.

Inputs taken from the recorded log (``companion run`` / ``sitl fly`` sessions):

* camera frames: ``/camera/image`` (the JPEG exactly as the live app received and decoded it);
* frame-time telemetry: the ``/pose/telemetry`` message whose timestamp equals an image's (the body pose
  the live pipeline used for that frame); every other ``/pose/telemetry`` message is a publish tick;
* SITL ground truth (``/pose/groundtruth`` at frame times): the oracle perception's ``T_world_cam``;
* the live keyframe latencies (``/keyframe`` ``latency_ms``), which place each keyframe's completion
  between the recorded publish ticks.

The same :class:`~companion.app.pipeline.LocalisationPipeline` and
:class:`~companion.app.publisher.EstimatePublisher` as the live app run as a discrete-event simulation
(no clock, no MAVSDK): frame ``i`` starts at ``max(t_i, completion of frame i-1)``, a keyframe completes
at ``t_i + latency_i`` (the recorded latency of that frame, or the median recorded latency for a keyframe
the live run did not make), publish ticks run at their recorded times with their recorded telemetry, and
health re-initialisation requests are applied to the next frame, as in ``CompanionApp``. Everything is
written to a new session MCAP with the live topics. Two replays of one log give identical estimates.

Measured on ``sitl fly --perception oracle`` sessions of the CI scenario (6 s and 20 s, the latter through
a 6 s blank-camera gap with LOST and re-initialisation): same keyframe set, optimised keyframe poses within
1.2e-13 m / 2.2e-13 deg of the live ones, every published estimate at the same tick within 5e-11 m, health
transitions at the same microsecond.

Known limits (the log lacks the data): the SITL ``blank`` flag of a frame (fog) is not recorded, so an
oracle replay would see the turbine through fog if a fog frame passed the keyframe image-quality check (the
simulator's fog frames do not); the link state and telemetry ages are not recorded (replay takes them as
fresh); publish ticks at which the live app had no telemetry are not recorded and are not replayed; frames
dropped by the recorder (queue full) or decimated by ``log.image_decimation`` are missing; the frame ``seq``
is not recorded (replay numbers the logged frames).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.app.perception import PerceptionMode, make_perception
from companion.app.pipeline import FrameSkipped, LocalisationPipeline
from companion.app.publisher import EstimatePublisher
from companion.app.session_log import log_frame, log_keyframe, log_reinit
from companion.core.frames import Pose, rotation_angle_rad
from companion.core.health import HealthInputs, HealthStatus
from companion.errors import ConfigError, LogError
from companion.io import log_schema as ls
from companion.io.config import AppConfig, load_config
from companion.io.frame_source import Frame
from companion.io.mcap_read import iter_messages, read_metadata, read_session
from companion.progress import progress

log = logging.getLogger(__name__)

#: Config sections that change what the pipeline or publisher computes (compared against the recording).
PIPELINE_SECTIONS: tuple[str, ...] = (
    "camera",
    "mount",
    "turbine",
    "keyframes",
    "search",
    "graph",
    "perception",
    "output",
    "filter",
    "health",
)

#: Recorder queue depth above which replay waits for the writer (replay must never drop a message).
_MAX_QUEUE_DEPTH = 200


# ---- results ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class KeyframeEstimate:
    """One keyframe of a run: frame time, optimised body pose (NED, m), correspondences found."""

    time_usec: int
    index: int
    T_world_body: Pose
    n_points: int
    n_lines: int


@dataclass(frozen=True)
class PublishedEstimate:
    """One estimate that would have gone to the autopilot (at a publish tick)."""

    time_usec: int
    T_world_body: Pose
    reset_counter: int


@dataclass(frozen=True)
class Reproduction:
    """How the replay matches the recorded run.

    Keyframes are matched by frame time; differences are over the common keyframes (NaN if none).
    Published estimates are matched by tick time; they also depend on the recorded timing (see module doc).
    """

    keyframes_recorded: int
    keyframes_replayed: int
    keyframes_only_recorded: tuple[int, ...]
    keyframes_only_replayed: tuple[int, ...]
    keyframe_max_position_diff_m: float
    keyframe_max_rotation_diff_deg: float
    published_recorded: int
    published_replayed: int
    published_common: int
    published_max_position_diff_m: float
    published_max_rotation_diff_deg: float

    @property
    def keyframe_set_equal(self) -> bool:
        return not self.keyframes_only_recorded and not self.keyframes_only_replayed

    def within(self, position_m: float, rotation_deg: float) -> bool:
        """Same keyframe set and every common keyframe pose within the given tolerances."""
        return (
            self.keyframe_set_equal
            and (self.keyframes_replayed == 0 or self.keyframe_max_position_diff_m <= position_m)
            and (self.keyframes_replayed == 0 or self.keyframe_max_rotation_diff_deg <= rotation_deg)
        )

    def summary(self) -> str:
        sets = (
            "same set"
            if self.keyframe_set_equal
            else (
                f"sets differ: {len(self.keyframes_only_recorded)} only recorded, "
                f"{len(self.keyframes_only_replayed)} only replayed"
            )
        )
        kf = (
            f"keyframes {self.keyframes_replayed} replayed / {self.keyframes_recorded} recorded ({sets}), "
            f"max diff {_fmt(self.keyframe_max_position_diff_m, 'm')} / "
            f"{_fmt(self.keyframe_max_rotation_diff_deg, 'deg')}"
        )
        pub = (
            f"published {self.published_replayed} replayed / {self.published_recorded} recorded "
            f"({self.published_common} at the same ticks), max diff {_fmt(self.published_max_position_diff_m, 'm')}"
            f" / {_fmt(self.published_max_rotation_diff_deg, 'deg')}"
        )
        return f"{kf}\n{pub}"


@dataclass(frozen=True)
class ReplayResult:
    """What :func:`replay_session` did."""

    log_path: str
    out_path: str
    config_path: str
    frames: int
    frames_without_telemetry: int
    keyframes: tuple[KeyframeEstimate, ...]
    published: tuple[PublishedEstimate, ...]
    health_events: tuple[str, ...]
    reproduction: Reproduction
    #: Pipeline config sections that differ from the recorded run's (empty: same config).
    config_differences: tuple[str, ...]
    warnings: tuple[str, ...]
    messages_written: int
    messages_dropped: int
    wall_s: float


def _fmt(v: float, unit: str) -> str:
    return "n/a" if not math.isfinite(v) else f"{v:.3g} {unit}"


# ---- configuration ----------------------------------------------------------------------------------
def _recorded_config_path(log_path: Path, metadata: Mapping[str, Mapping[str, str]]) -> Path:
    src = metadata.get("config", {}).get("source")
    if not src:
        raise ConfigError(f"{log_path}: the log has no recorded config path; pass --config FILE")
    p = Path(src)
    if p.is_file():
        return p
    alt = log_path.parent / p.name
    if alt.is_file():
        log.info("recorded config %s not found; using %s next to the log", p, alt)
        return alt
    raise ConfigError(f"{log_path}: recorded config {p} not found; pass --config FILE")


def config_differences(config: AppConfig, recorded: Mapping[str, str]) -> tuple[str, ...]:
    """Names of the :data:`PIPELINE_SECTIONS` whose values differ from the recorded ``config`` metadata."""
    from companion.app.runner import config_metadata

    now = config_metadata(config)
    out = []
    for sec in PIPELINE_SECTIONS:
        if sec not in recorded:
            continue
        try:
            if json.loads(now.get(sec, "null")) != json.loads(recorded[sec]):
                out.append(sec)
        except json.JSONDecodeError:
            out.append(sec)
    return tuple(out)


def resolve_config(
    log_path: str | os.PathLike[str],
    config: AppConfig | str | os.PathLike[str] | None = None,
    model: str | os.PathLike[str] | None = None,
) -> AppConfig:
    """The config a replay uses: ``config`` (an AppConfig or a file) or the recorded config file; ``model``
    replaces the perception model (and selects CNN perception)."""
    p = Path(log_path)
    if isinstance(config, AppConfig):
        cfg = config
    else:
        cfg = load_config(Path(config) if config is not None else _recorded_config_path(p, read_metadata(p)))
    if model is not None:
        m = Path(model)
        if not m.is_file():
            raise ConfigError(f"--model: file not found: {m}")
        cfg = dataclasses.replace(
            cfg, perception=dataclasses.replace(cfg.perception, mode=PerceptionMode.CNN, model=m.resolve())
        )
    return cfg


# ---- the recorded inputs ----------------------------------------------------------------------------
@dataclass(frozen=True)
class _Inputs:
    frame_times: tuple[int, ...]
    frame_telemetry: Mapping[int, Pose]
    ticks: tuple[tuple[int, Pose], ...]
    groundtruth: Mapping[int, Pose]
    latency_ms: Mapping[int, float]
    keyframes: tuple[KeyframeEstimate, ...]
    published: tuple[PublishedEstimate, ...]
    scene_turbine_usec: int | None


def _read_inputs(p: Path) -> _Inputs:
    topics = [
        ls.TOPIC_POSE_TELEMETRY,
        ls.TOPIC_POSE_TELEMETRY_FRAME,
        ls.TOPIC_POSE_GROUNDTRUTH,
        ls.TOPIC_KEYFRAME,
        ls.TOPIC_POSE_PUBLISHED,
        ls.TOPIC_ESTIMATE_SENT,
        ls.TOPIC_SCENE_TURBINE,
    ]
    s = read_session(p, topics=topics)
    frame_times = sorted({r.time_usec for r in iter_messages(p, [ls.TOPIC_CAMERA_IMAGE])})
    if not frame_times:
        raise LogError(f"{p}: no camera frames ({ls.TOPIC_CAMERA_IMAGE}) to replay")
    fset = set(frame_times)
    frame_tel: dict[int, Pose] = {}
    ticks: list[tuple[int, Pose]] = []
    split = ls.TOPIC_POSE_TELEMETRY_FRAME in s.poses  # format 2: frame-time telemetry on its own channel
    for r in s.poses.get(ls.TOPIC_POSE_TELEMETRY_FRAME, ()):
        frame_tel.setdefault(r.time_usec, r.pose)
    for r in s.poses.get(ls.TOPIC_POSE_TELEMETRY, ()):
        if not split and r.time_usec in fset and r.time_usec not in frame_tel:
            frame_tel[r.time_usec] = r.pose
        else:
            ticks.append((r.time_usec, r.pose))
    gt = {r.time_usec: r.pose for r in s.poses.get(ls.TOPIC_POSE_GROUNDTRUTH, ())}
    kfs = tuple(
        KeyframeEstimate(
            k.time_usec,
            k.index,
            k.T_world_body_optimised,
            int(k.counts.get("points", 0)),
            int(k.counts.get("lines", 0)),
        )
        for k in s.keyframes
        if k.T_world_body_optimised is not None
    )
    resets = {e.time_usec: e.reset_counter for e in s.estimates_sent}
    pub = tuple(
        PublishedEstimate(r.time_usec, r.pose, resets.get(r.time_usec, 0))
        for r in s.poses.get(ls.TOPIC_POSE_PUBLISHED, ())
    )
    scene = s.scenes.get(ls.TOPIC_SCENE_TURBINE, ())
    return _Inputs(
        frame_times=tuple(frame_times),
        frame_telemetry=frame_tel,
        ticks=tuple(sorted(ticks, key=lambda x: x[0])),
        groundtruth=gt,
        latency_ms={k.time_usec: k.latency_ms for k in s.keyframes if math.isfinite(k.latency_ms)},
        keyframes=kfs,
        published=pub,
        scene_turbine_usec=scene[0].time_usec if scene else None,
    )


def _frames(p: Path, inputs: _Inputs, T_body_cam: Pose) -> Iterator[tuple[int, Frame | None]]:
    """(time, frame) per recorded camera image in time order; frame None when it has no frame-time telemetry.

    ``meta["T_world_cam"]`` is rebuilt from the recorded ground truth (for the oracle perception)."""
    seq = 0
    seen: set[int] = set()
    for rec in iter_messages(p, [ls.TOPIC_CAMERA_IMAGE]):
        assert isinstance(rec, ls.ImageRecord)
        t = rec.time_usec
        if t in seen:
            continue
        seen.add(t)
        if t not in inputs.frame_telemetry:
            yield t, None
            continue
        meta: dict[str, object] = {}
        gt = inputs.groundtruth.get(t)
        if gt is not None:
            meta["T_world_cam"] = (gt @ T_body_cam).as_matrix().tolist()
        jpeg = rec.data if rec.format == "jpeg" else None
        yield t, Frame(t, seq, rec.decode_rgb(), jpeg, meta)
        seq += 1


# ---- the replay -------------------------------------------------------------------------------------
class _Replayer:
    """The live app's control flow (``CompanionApp``) on recorded inputs and simulated time."""

    def __init__(
        self,
        config: AppConfig,
        inputs: _Inputs,
        out_path: Path,
        log_path: Path,
        config_path: str,
        recorded_meta: Mapping[str, Mapping[str, str]],
    ) -> None:
        from companion.app.runner import config_metadata
        from companion.io.mcap_log import SessionRecorder

        self.config = config
        self.inputs = inputs
        perception = make_perception(config.perception, config.camera, config.turbine.skeleton())
        self.pipeline = LocalisationPipeline.from_config(config, perception)
        self.publisher = EstimatePublisher(config.filter, config.health)
        rc = dataclasses.replace(config.log.recorder, fsync=False, queue_max_messages=100_000, queue_max_bytes=1 << 30)
        self.rec = SessionRecorder(out_path, rc, session={"app": "companion replay", "replay_of": str(log_path)})
        self.rec.add_metadata("config", config_metadata(config))
        self.rec.add_metadata("model", {"path": str(config.perception.model), "mode": config.perception.mode.value})
        src_session = recorded_meta.get(ls.SESSION_METADATA_NAME, {})
        self.rec.add_metadata(
            "replay",
            {
                "source_log": str(log_path),
                "config": config_path,
                "source_app": src_session.get("app", ""),
                "source_created_unix_s": src_session.get("created_unix_s", ""),
            },
        )
        lat = [v for v in inputs.latency_ms.values()]
        self.default_latency_usec = round(float(np.median(lat)) * 1e3) if lat else 0
        self.visible = 0.0
        self.reinit_requested = False
        self.tick_i = 0
        self.path: list[np.ndarray] = []
        self.keyframes: list[KeyframeEstimate] = []
        self.published: list[PublishedEstimate] = []
        self.health_events: list[str] = []

    # -- ticks and health ---------------------------------------------------------------------------
    def _inputs(self, t: int) -> HealthInputs:
        # Replay takes the link and telemetry as fresh (the recording holds no link state or sample ages).
        return HealthInputs(t, 0.0, 0.0, self.visible)

    def _after_health(self, status: HealthStatus) -> None:
        for ev in status.events:
            self.health_events.append(f"{ev.time_usec} {ev.previous.name} -> {ev.state.name}: {ev.reason}")
            self.rec.log_health(ev.time_usec, ev.state, status.quality_percent, ev.reason)
        if status.reinitialise:
            self.reinit_requested = True

    def run_ticks_before(self, t_usec: int | None) -> None:
        """Publish ticks with time < ``t_usec`` (all remaining ones if None)."""
        ticks = self.inputs.ticks
        while self.tick_i < len(ticks) and (t_usec is None or ticks[self.tick_i][0] < t_usec):
            now, T_tel = ticks[self.tick_i]
            self.tick_i += 1
            self._after_health(self.publisher.tick(self._inputs(now)))
            self.rec.log_pose(ls.TOPIC_POSE_TELEMETRY, now, T_tel)
            est = self.publisher.estimate(now, T_tel)
            if est is None:
                continue
            self.published.append(PublishedEstimate(est.time_usec, est.T_world_body, est.reset_counter))
            self.rec.log_pose(ls.TOPIC_POSE_PUBLISHED, est.time_usec, est.T_world_body)
            self.rec.log_estimate_sent(
                est.time_usec, est.T_world_body.t, est.rpy_rad, est.covariance_urt21(), est.reset_counter
            )

    # -- frames ------------------------------------------------------------------------------------
    def process(self, frame: Frame, start_usec: int) -> int:
        """Process one frame that starts at ``start_usec``; returns its completion time."""
        self.run_ticks_before(start_usec)
        T_tel = self.inputs.frame_telemetry[frame.time_usec]
        if self.reinit_requested:
            self.reinit_requested = False
            seed = self.publisher.reinit_seed(frame.time_usec, T_tel)
            self.pipeline.reinitialise(seed)
            log_reinit(self.rec, frame.time_usec, seed)
        out = self.pipeline.process(frame, T_tel)
        rec = self.rec
        img = frame.jpeg if frame.jpeg else frame.rgb
        gt = self.inputs.groundtruth.get(frame.time_usec)
        log_frame(rec, frame.time_usec, img, T_tel, self.pipeline.T_body_cam, self.pipeline.cam, gt)
        if isinstance(out, FrameSkipped):
            self.visible = out.prior_visible_fraction
            return start_usec
        lat_ms = self.inputs.latency_ms.get(frame.time_usec)
        lat_usec = self.default_latency_usec if lat_ms is None else round(lat_ms * 1e3)
        done = max(frame.time_usec + lat_usec, start_usec)
        self.run_ticks_before(done)
        self.visible = self.pipeline.prior_visible_fraction(out.T_world_body)
        verdict = self.publisher.on_keyframe(out, self._inputs(done))
        self._after_health(verdict.health)
        size = (self.config.camera.width_px, self.config.camera.height_px)
        log_keyframe(rec, out, size, (done - frame.time_usec) / 1e3, verdict.gate.outcome.value, self.path,
                     self.pipeline.cam_hm)
        self.keyframes.append(KeyframeEstimate(out.time_usec, out.index, out.T_world_body, out.n_points, out.n_lines))
        return done

    def wait_for_writer(self) -> None:
        while self.rec.stats().queue_depth > _MAX_QUEUE_DEPTH:
            time.sleep(0.002)


def _reproduction(
    recorded: _Inputs, keyframes: list[KeyframeEstimate], published: list[PublishedEstimate]
) -> Reproduction:
    a = {k.time_usec: k for k in recorded.keyframes}
    b = {k.time_usec: k for k in keyframes}
    common = sorted(set(a) & set(b))
    dp = [float(np.linalg.norm(a[t].T_world_body.t - b[t].T_world_body.t)) for t in common]
    dr = [math.degrees(rotation_angle_rad(a[t].T_world_body.R, b[t].T_world_body.R)) for t in common]
    pa = {e.time_usec: e for e in recorded.published}
    pb = {e.time_usec: e for e in published}
    pc = sorted(set(pa) & set(pb))
    pdp = [float(np.linalg.norm(pa[t].T_world_body.t - pb[t].T_world_body.t)) for t in pc]
    pdr = [math.degrees(rotation_angle_rad(pa[t].T_world_body.R, pb[t].T_world_body.R)) for t in pc]
    return Reproduction(
        keyframes_recorded=len(a),
        keyframes_replayed=len(b),
        keyframes_only_recorded=tuple(sorted(set(a) - set(b))),
        keyframes_only_replayed=tuple(sorted(set(b) - set(a))),
        keyframe_max_position_diff_m=max(dp, default=math.nan),
        keyframe_max_rotation_diff_deg=max(dr, default=math.nan),
        published_recorded=len(pa),
        published_replayed=len(pb),
        published_common=len(pc),
        published_max_position_diff_m=max(pdp, default=math.nan),
        published_max_rotation_diff_deg=max(pdr, default=math.nan),
    )


def _recording_warnings(meta: Mapping[str, Mapping[str, str]], cfg: AppConfig, inputs: _Inputs) -> list[str]:
    out = []
    try:
        rec = json.loads(meta.get("config", {}).get("log", "{}")).get("recorder", {})
    except (json.JSONDecodeError, AttributeError):
        rec = {}
    if rec.get("image_decimation", 1) != 1:
        out.append(f"the run logged every {rec['image_decimation']}th frame only: replay sees a subset of frames")
    if rec.get("image_scale", 1.0) != 1.0:
        out.append(f"frames were logged at scale {rec['image_scale']}: replay sees down-sampled frames")
    if cfg.perception.mode is PerceptionMode.ORACLE and not inputs.groundtruth:
        raise ConfigError(
            f"perception mode 'oracle' needs {ls.TOPIC_POSE_GROUNDTRUTH} in the log (SITL only); "
            "pass --model for the CNN"
        )
    return out


def replay_session(
    log_path: str | os.PathLike[str],
    out_path: str | os.PathLike[str],
    config: AppConfig | str | os.PathLike[str] | None = None,
    *,
    model: str | os.PathLike[str] | None = None,
    show_progress: bool = False,
) -> ReplayResult:
    """Re-run keyframe selection, perception, search, the graph and the publisher on a recorded session and
    write a new session MCAP to ``out_path``.

    ``config``: an AppConfig, a config file, or None for the recorded run's config file (metadata
    ``config["source"]``, or a file of that name next to the log). ``model`` replaces the perception model.
    ``show_progress``: a bar of the frames replayed, on a terminal (:func:`companion.progress.progress`).
    Raises LogError for an unreadable log, ConfigError for a missing/invalid config.
    """
    t_wall = time.perf_counter()
    p, out = Path(log_path), Path(out_path)
    meta = read_metadata(p)
    if out.exists() and out.resolve() == p.resolve():
        raise LogError(f"{out}: replay output must not overwrite its input log")
    if isinstance(config, AppConfig):
        cfg_path = str(config.source)
    elif config is not None:
        cfg_path = str(config)
    else:
        cfg_path = str(_recorded_config_path(p, meta))
    cfg = resolve_config(p, config if config is not None else cfg_path, model)
    inputs = _read_inputs(p)
    warnings = _recording_warnings(meta, cfg, inputs)
    diffs = config_differences(cfg, meta.get("config", {}))
    if diffs:
        log.info("replaying with a config that differs from the recording in: %s", ", ".join(diffs))
    r = _Replayer(cfg, inputs, out, p, cfg_path, meta)
    n_frames = n_no_tel = 0
    try:
        t_scene = inputs.scene_turbine_usec if inputs.scene_turbine_usec is not None else inputs.frame_times[0]
        r.rec.log_scene(ls.TOPIC_SCENE_TURBINE, t_scene, r.pipeline.skeleton.points_ned_m)
        busy_until = 0
        frames = _frames(p, inputs, r.pipeline.T_body_cam)
        for t, frame in progress(frames, len(inputs.frame_times), "replay", show_progress):
            if frame is None:
                n_no_tel += 1
                continue
            n_frames += 1
            busy_until = r.process(frame, max(t, busy_until))
            r.wait_for_writer()
        r.run_ticks_before(None)
    finally:
        st = r.rec.close()
    if n_no_tel:
        warnings.append(f"{n_no_tel} frames had no frame-time telemetry in the log and were not replayed")
    if st.total_dropped:
        warnings.append(
            f"{st.total_dropped} messages could not be written to {out}" + (f" ({st.error})" if st.error else "")
        )
    for w in warnings:
        log.warning("%s", w)
    return ReplayResult(
        log_path=str(p),
        out_path=str(out),
        config_path=cfg_path,
        frames=n_frames,
        frames_without_telemetry=n_no_tel,
        keyframes=tuple(r.keyframes),
        published=tuple(r.published),
        health_events=tuple(r.health_events),
        reproduction=_reproduction(inputs, r.keyframes, r.published),
        config_differences=diffs,
        warnings=tuple(warnings),
        messages_written=st.total_written,
        messages_dropped=st.total_dropped,
        wall_s=time.perf_counter() - t_wall,
    )


__all__ = [
    "KeyframeEstimate",
    "PublishedEstimate",
    "ReplayResult",
    "Reproduction",
    "config_differences",
    "replay_session",
    "resolve_config",
]
