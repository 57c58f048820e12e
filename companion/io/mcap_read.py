"""Reading session logs: typed records per topic, streaming iteration, and crash recovery.

* :func:`read_session` -> :class:`Session` (all records of a file, grouped per topic, in log-time order).
* :func:`iter_messages` streams typed records (:data:`~companion.io.log_schema.LogRecord`) in log-time
  order, optionally for some topics only: the building block for replay/compare/report.
* :func:`recover` rewrites a file that lacks its summary/footer (the recorder was killed) or has a
  damaged tail into a clean, indexed copy, reading it front to back with the mcap stream reader.

Channels are decoded by schema name (Foxglove protobuf schemas and our ``turbine_loc.*`` JSON
schemas); other channels are ignored (listed in ``Session.ignored_topics``). A file that is not
MCAP, not one of ours (no ``turbine_loc`` metadata), truncated or corrupt raises
:class:`~companion.errors.LogError` with one line naming the file.
"""

from __future__ import annotations

import json
import logging
import os
import struct
from collections import Counter, defaultdict
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import NDArray

from companion.core.frames import Pose
from companion.errors import LogError, TurbineLocError
from companion.io import log_schema as ls
from companion.io.log_schema import (
    AnnotationRecord,
    CalibrationRecord,
    DiagnosticsRecord,
    EstimateSentRecord,
    HealthRecord,
    ImageRecord,
    KeyframeRecord,
    LogLineRecord,
    LogRecord,
    PoseErrorRecord,
    PoseRecord,
    SceneRecord,
    TransformRecord,
)

log = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"


def _read_errors() -> tuple[type[BaseException], ...]:
    """Exceptions that mean 'this file is damaged' when they escape the mcap/protobuf/zstd readers."""
    from google.protobuf.message import DecodeError
    from mcap.exceptions import McapError
    from zstandard import ZstdError

    # ValueError covers mcap's CRCValidationError, JSONDecodeError and UnicodeDecodeError;
    # RuntimeError covers lz4; ValidationError (a TurbineLocError) a decoded pose that is not a rotation.
    return (McapError, DecodeError, ZstdError, struct.error, ValueError, KeyError, IndexError, TypeError,
            RuntimeError, EOFError, OverflowError, TurbineLocError)


# ---- the session ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Session:
    """Everything in one session file, grouped by topic and sorted by time.

    Mappings are keyed by topic (e.g. ``poses[TOPIC_POSE_TELEMETRY]``); ``metadata`` by metadata name.
    """

    path: str
    metadata: Mapping[str, Mapping[str, str]] = field(default_factory=dict)
    images: Mapping[str, tuple[ImageRecord, ...]] = field(default_factory=dict)
    annotations: Mapping[str, tuple[AnnotationRecord, ...]] = field(default_factory=dict)
    poses: Mapping[str, tuple[PoseRecord, ...]] = field(default_factory=dict)
    transforms: tuple[TransformRecord, ...] = ()
    scenes: Mapping[str, tuple[SceneRecord, ...]] = field(default_factory=dict)
    health: tuple[HealthRecord, ...] = ()
    diagnostics: tuple[DiagnosticsRecord, ...] = ()
    estimates_sent: tuple[EstimateSentRecord, ...] = ()
    keyframes: tuple[KeyframeRecord, ...] = ()
    pose_errors: Mapping[str, tuple[PoseErrorRecord, ...]] = field(default_factory=dict)
    log_lines: tuple[LogLineRecord, ...] = ()
    calibrations: tuple[CalibrationRecord, ...] = ()
    ignored_topics: tuple[str, ...] = ()
    message_counts: Mapping[str, int] = field(default_factory=dict)

    @property
    def topics(self) -> tuple[str, ...]:
        """Decoded topics, sorted."""
        return tuple(sorted(self.message_counts))

    @property
    def time_range_usec(self) -> tuple[int, int] | None:
        """(first, last) ``time_usec`` over all decoded records, None for an empty session."""
        ts = [r.time_usec for r in self.all_records()]
        return (min(ts), max(ts)) if ts else None

    def all_records(self) -> Iterator[LogRecord]:
        for group in (self.images, self.annotations, self.poses, self.scenes, self.pose_errors):
            for recs in group.values():
                yield from recs
        yield from self.transforms
        yield from self.health
        yield from self.diagnostics
        yield from self.estimates_sent
        yield from self.keyframes
        yield from self.log_lines
        yield from self.calibrations

    def pose_track(self, topic: str) -> tuple[NDArray[np.int64], tuple[Pose, ...]]:
        """(time_usec (N,), poses) of a PoseInFrame topic; empty if absent."""
        recs = self.poses.get(topic, ())
        return np.array([r.time_usec for r in recs], dtype=np.int64), tuple(r.pose for r in recs)


@dataclass(frozen=True)
class RecoverResult:
    """Outcome of :func:`recover`: what was salvaged and why reading stopped."""

    path_in: str
    path_out: str
    messages: int
    messages_per_topic: Mapping[str, int]
    chunks: int
    chunks_unreadable: int
    metadata: int
    attachments: int
    orphan_messages: int  # messages whose channel definition was lost
    complete: bool  # the input had its data-end record (it was closed cleanly)
    stop_reason: str  # "" when the input was read to its end
    bytes_in: int
    bytes_salvaged: int  # input offset up to which records were read
    time_range_usec: tuple[int, int] | None


# ---- decoding ------------------------------------------------------------------------------------
def _usec(log_time_ns: int) -> int:
    return int(log_time_ns) // 1000


def _pose(position: Any, orientation: Any) -> Pose:
    q = np.array([orientation.w, orientation.x, orientation.y, orientation.z], dtype=float)
    return Pose.from_quat_wxyz(q, np.array([position.x, position.y, position.z], dtype=float))


def _meta(kvs: Iterable[Any]) -> dict[str, str]:
    return {kv.key: kv.value for kv in kvs}


def _uv(points: Iterable[Any], scale: float) -> NDArray[np.float64]:
    a = np.array([[p.x, p.y] for p in points], dtype=np.float64).reshape(-1, 2)
    return a / scale - 0.5


def _decode_image(topic: str, t: int, data: bytes) -> ImageRecord:
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

    m = CompressedImage.FromString(data)
    return ImageRecord(topic=topic, time_usec=t, frame_id=m.frame_id, format=m.format, data=bytes(m.data))


def _decode_annotations(topic: str, t: int, data: bytes) -> AnnotationRecord:
    from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations

    m = ImageAnnotations.FromString(data)
    pred = meas = np.zeros((0, 2))
    polys: list[NDArray[np.float64]] = []
    for pa in m.points:
        md = _meta(pa.metadata)
        scale = float(md.get(ls.UV_SCALE_KEY, "1.0"))
        role = md.get(ls.ROLE_KEY)
        if role == ls.ROLE_PREDICTED:
            pred = _uv(pa.points, scale)
        elif role == ls.ROLE_MEASURED:
            meas = _uv(pa.points, scale)
        elif role == ls.ROLE_POLYLINE:
            polys.append(_uv(pa.points, scale))
    return AnnotationRecord(topic=topic, time_usec=t, predicted_uv_px=pred, measured_uv_px=meas,
                            polylines_uv_px=tuple(polys))


def _decode_pose(topic: str, t: int, data: bytes) -> PoseRecord:
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

    m = PoseInFrame.FromString(data)
    return PoseRecord(topic=topic, time_usec=t, frame_id=m.frame_id, pose=_pose(m.pose.position, m.pose.orientation))


def _decode_transform(topic: str, t: int, data: bytes) -> TransformRecord:
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform

    m = FrameTransform.FromString(data)
    return TransformRecord(topic=topic, time_usec=t, parent_frame_id=m.parent_frame_id,
                           child_frame_id=m.child_frame_id, T_parent_child=_pose(m.translation, m.rotation))


def _decode_scene(topic: str, t: int, data: bytes) -> SceneRecord:
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    m = SceneUpdate.FromString(data)
    skel: NDArray[np.float64] | None = None
    lines: tuple[tuple[int, int], ...] = ()
    path: NDArray[np.float64] | None = None
    named: dict[str, NDArray[np.float64]] = {}
    frame_id = ""
    for e in m.entities:
        if not e.lines:
            continue
        line = e.lines[0]
        pts = np.array([[p.x, p.y, p.z] for p in line.points], dtype=np.float64).reshape(-1, 3)
        if e.id == ls.ENTITY_TURBINE:
            skel = pts
            idx = list(line.indices)
            lines = tuple((idx[k], idx[k + 1]) for k in range(0, len(idx) - 1, 2))
            frame_id = e.frame_id
        elif e.id == ls.ENTITY_PATH:
            path = pts
            frame_id = e.frame_id
        elif e.id.startswith(ls.ENTITY_PATH + "_"):
            named[e.id[len(ls.ENTITY_PATH) + 1:]] = pts
            frame_id = e.frame_id
    return SceneRecord(topic=topic, time_usec=t, frame_id=frame_id, skeleton_points_m=skel, skeleton_lines=lines,
                       path_m=path, named_paths_m=named)


def _f(v: Any) -> float:
    return float("nan") if v is None else float(v)


def _farr(v: Any) -> NDArray[np.float64]:
    return np.array([_f(x) for x in v], dtype=np.float64)


def _decode_health(topic: str, t: int, data: bytes) -> HealthRecord:
    d = json.loads(data)
    return HealthRecord(time_usec=t, state=str(d["state"]), quality_percent=_f(d["quality_percent"]),
                        reason=str(d.get("reason", "")), topic=topic)


def _decode_diagnostics(topic: str, t: int, data: bytes) -> DiagnosticsRecord:
    d = json.loads(data)
    return DiagnosticsRecord(time_usec=t, name=str(d["name"]), values=dict(d["values"]), topic=topic)


def _decode_estimate(topic: str, t: int, data: bytes) -> EstimateSentRecord:
    d = json.loads(data)
    return EstimateSentRecord(time_usec=t, pos_ned_m=_farr(d["pos_ned_m"]), rpy_rad=_farr(d["rpy_rad"]),
                              covariance=_farr(d["covariance"]), reset_counter=int(d["reset_counter"]), topic=topic)


def _decode_keyframe(topic: str, t: int, data: bytes) -> KeyframeRecord:
    d = json.loads(data)
    opt = d.get("optimised")
    return KeyframeRecord(
        time_usec=t,
        index=int(d["index"]),
        T_world_body_telemetry=ls.pose_from_json(d["telemetry"]),
        T_world_body_optimised=None if opt is None else ls.pose_from_json(opt),
        counts={str(k): int(v) for k, v in d.get("counts", {}).items()},
        latency_ms=_f(d.get("latency_ms")),
        timings_ms={str(k): _f(v) for k, v in d.get("timings_ms", {}).items()},
        topic=topic,
    )


def _decode_pose_error(topic: str, t: int, data: bytes) -> PoseErrorRecord:
    d = json.loads(data)
    return PoseErrorRecord(time_usec=t, translation_m=_f(d["translation_m"]), error_ned_m=_farr(d["error_ned_m"]),
                           rotation_deg=_f(d["rotation_deg"]), position_nees=_f(d.get("position_nees")),
                           position_sigma_m=_f(d.get("position_sigma_m")), topic=topic)


def _decode_log(topic: str, t: int, data: bytes) -> LogLineRecord:
    from foxglove_schemas_protobuf.Log_pb2 import Log

    m = Log.FromString(data)
    return LogLineRecord(time_usec=t, level=Log.Level.Name(m.level), name=m.name, message=m.message, topic=topic)


def _decode_calibration(topic: str, t: int, data: bytes) -> CalibrationRecord:
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration

    m = CameraCalibration.FromString(data)
    return CalibrationRecord(time_usec=t, frame_id=m.frame_id, width_px=int(m.width), height_px=int(m.height),
                             K=np.array(list(m.K), dtype=np.float64).reshape(3, 3), dist=tuple(float(v) for v in m.D),
                             distortion_model=m.distortion_model, topic=topic)


#: schema name -> (message encoding, decoder(topic, time_usec, data) -> record)
_DECODERS: dict[str, tuple[str, Any]] = {
    ls.SCHEMA_COMPRESSED_IMAGE: ("protobuf", _decode_image),
    ls.SCHEMA_IMAGE_ANNOTATIONS: ("protobuf", _decode_annotations),
    ls.SCHEMA_POSE_IN_FRAME: ("protobuf", _decode_pose),
    ls.SCHEMA_FRAME_TRANSFORM: ("protobuf", _decode_transform),
    ls.SCHEMA_SCENE_UPDATE: ("protobuf", _decode_scene),
    ls.SCHEMA_HEALTH: ("json", _decode_health),
    ls.SCHEMA_DIAGNOSTICS: ("json", _decode_diagnostics),
    ls.SCHEMA_ESTIMATE_SENT: ("json", _decode_estimate),
    ls.SCHEMA_KEYFRAME: ("json", _decode_keyframe),
    ls.SCHEMA_POSE_ERROR: ("json", _decode_pose_error),
    ls.SCHEMA_LOG: ("protobuf", _decode_log),
    ls.SCHEMA_CAMERA_CALIBRATION: ("protobuf", _decode_calibration),
}


# ---- opening and checking -----------------------------------------------------------------------
def _open_checked(path: str | os.PathLike[str]) -> IO[bytes]:
    """Open an MCAP file for seeking reads; LogError unless it starts and ends with the MCAP magic."""
    p = Path(path)
    try:
        fh = open(p, "rb")  # noqa: SIM115 (returned to the caller, who closes it)
    except FileNotFoundError:
        raise LogError(f"{p}: file not found") from None
    except OSError as exc:
        raise LogError(f"{p}: cannot open: {exc.strerror}") from None
    try:
        head = fh.read(8)
        size = fh.seek(0, os.SEEK_END)
        if head != MCAP_MAGIC:
            raise LogError(f"{p}: not an MCAP file (no MCAP magic at the start)")
        fh.seek(-8, os.SEEK_END)
        if size < 16 or fh.read(8) != MCAP_MAGIC:
            raise LogError(f"{p}: truncated MCAP file (no footer: recording interrupted?); "
                           f"run `companion log-recover {p} --out FIXED.mcap`")
        fh.seek(0)
    except BaseException:
        fh.close()
        raise
    return fh


def _check_ours(p: Path, metadata: Mapping[str, Mapping[str, str]]) -> None:
    meta = metadata.get(ls.SESSION_METADATA_NAME)
    if meta is None or meta.get("format") != ls.SESSION_FORMAT:
        raise LogError(f"{p}: not a turbine-loc session (no '{ls.SESSION_METADATA_NAME}' metadata)")
    version = meta.get("format_version", "")
    if version.split(".")[0] not in ls.READABLE_FORMAT_VERSIONS:
        raise LogError(f"{p}: session format version {version!r} not supported (this build reads "
                       f"{', '.join(ls.READABLE_FORMAT_VERSIONS)})")


def read_metadata(path: str | os.PathLike[str]) -> dict[str, dict[str, str]]:
    """All metadata records of a session file, by name (later records of the same name win)."""
    from mcap.reader import SeekingReader

    p = Path(path)
    with _open_checked(p) as fh:
        try:
            reader = SeekingReader(fh, validate_crcs=True)
            out = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        except _read_errors() as exc:
            raise LogError(f"{p}: corrupt MCAP file: {_short(exc)}") from None
    _check_ours(p, out)
    return out


def _short(exc: BaseException) -> str:
    msg = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return f"{type(exc).__name__}: {msg}"[:200] if msg else type(exc).__name__


def iter_messages(
    path: str | os.PathLike[str],
    topics: Iterable[str] | None = None,
    *,
    ignored: set[str] | None = None,
) -> Iterator[LogRecord]:
    """Typed records of a session in log-time order (only ``topics`` if given).

    Channels with schemas we do not write are skipped; their topics are added to ``ignored`` when a
    set is passed. Raises LogError (one line, naming the file) for a foreign, truncated or corrupt file,
    possibly after yielding the records before the damage.
    """
    from mcap.reader import SeekingReader

    p = Path(path)
    read_metadata(p)  # checks magic, footer and that the file is ours
    wanted = None if topics is None else set(topics)
    errors = _read_errors()
    with _open_checked(p) as fh:
        reader = SeekingReader(fh, validate_crcs=True)
        try:
            for schema, channel, message in reader.iter_messages(topics=wanted, log_time_order=True):
                dec = _DECODERS.get(schema.name) if schema is not None else None
                if dec is None or channel.message_encoding != dec[0]:
                    if ignored is not None:
                        ignored.add(channel.topic)
                    continue
                t = _usec(message.publish_time)  # the session clock (== log_time in format version 1)
                try:
                    rec = dec[1](channel.topic, t, message.data)
                except errors as exc:
                    raise LogError(f"{p}: corrupt message on {channel.topic} at {t} us: {_short(exc)}") from None
                yield rec
        except LogError:
            raise
        except errors as exc:
            raise LogError(f"{p}: corrupt MCAP file: {_short(exc)}") from None


def read_session(path: str | os.PathLike[str], topics: Iterable[str] | None = None) -> Session:
    """Read a whole session file (or only ``topics``) into a :class:`Session`."""
    p = Path(path)
    metadata = read_metadata(p)
    ignored: set[str] = set()
    groups: dict[str, defaultdict[str, list[Any]]] = {k: defaultdict(list) for k in
                                                      ("images", "annotations", "poses", "scenes", "errors")}
    flat: dict[str, list[Any]] = {k: [] for k in ("transforms", "health", "diagnostics", "estimates_sent",
                                                  "keyframes", "log_lines", "calibrations")}
    counts: Counter[str] = Counter()
    for rec in iter_messages(p, topics, ignored=ignored):
        counts[rec.topic] += 1
        if isinstance(rec, ImageRecord):
            groups["images"][rec.topic].append(rec)
        elif isinstance(rec, AnnotationRecord):
            groups["annotations"][rec.topic].append(rec)
        elif isinstance(rec, PoseRecord):
            groups["poses"][rec.topic].append(rec)
        elif isinstance(rec, SceneRecord):
            groups["scenes"][rec.topic].append(rec)
        elif isinstance(rec, TransformRecord):
            flat["transforms"].append(rec)
        elif isinstance(rec, HealthRecord):
            flat["health"].append(rec)
        elif isinstance(rec, DiagnosticsRecord):
            flat["diagnostics"].append(rec)
        elif isinstance(rec, EstimateSentRecord):
            flat["estimates_sent"].append(rec)
        elif isinstance(rec, KeyframeRecord):
            flat["keyframes"].append(rec)
        elif isinstance(rec, PoseErrorRecord):
            groups["errors"][rec.topic].append(rec)
        elif isinstance(rec, LogLineRecord):
            flat["log_lines"].append(rec)
        elif isinstance(rec, CalibrationRecord):
            flat["calibrations"].append(rec)
    return Session(
        path=str(p),
        metadata=metadata,
        images={k: tuple(v) for k, v in groups["images"].items()},
        annotations={k: tuple(v) for k, v in groups["annotations"].items()},
        poses={k: tuple(v) for k, v in groups["poses"].items()},
        scenes={k: tuple(v) for k, v in groups["scenes"].items()},
        transforms=tuple(flat["transforms"]),
        health=tuple(flat["health"]),
        diagnostics=tuple(flat["diagnostics"]),
        estimates_sent=tuple(flat["estimates_sent"]),
        keyframes=tuple(flat["keyframes"]),
        pose_errors={k: tuple(v) for k, v in groups["errors"].items()},
        log_lines=tuple(flat["log_lines"]),
        calibrations=tuple(flat["calibrations"]),
        ignored_topics=tuple(sorted(ignored)),
        message_counts=dict(counts),
    )


def list_channels(path: str | os.PathLike[str]) -> dict[str, str]:
    """topic -> schema name of every channel in the file's summary (ours or not)."""
    from mcap.reader import SeekingReader

    p = Path(path)
    with _open_checked(p) as fh:
        try:
            summary = SeekingReader(fh).get_summary()
        except _read_errors() as exc:
            raise LogError(f"{p}: corrupt MCAP file: {_short(exc)}") from None
    if summary is None:
        return {}
    return {c.topic: (summary.schemas[c.schema_id].name if c.schema_id in summary.schemas else "")
            for c in summary.channels.values()}


# ---- recovery -------------------------------------------------------------------------------------
def recover(path_in: str | os.PathLike[str], path_out: str | os.PathLike[str]) -> RecoverResult:
    """Salvage every readable record of ``path_in`` (e.g. after ``kill -9``: no summary, no footer,
    a half-written last chunk) into a clean, indexed MCAP at ``path_out``.

    Reads front to back with the mcap stream reader; chunks that fail their CRC or do not decompress
    are skipped (counted), reading stops at the first record that cannot be framed (the torn tail).
    """
    from mcap.exceptions import EndOfFile, RecordLengthLimitExceeded
    from mcap.records import Attachment, Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader, breakup_chunk
    from mcap.writer import CompressionType
    from mcap.writer import Writer as McapWriter

    pin, pout = Path(path_in), Path(path_out)
    try:
        if pout.resolve() == pin.resolve():
            raise LogError(f"{pout}: output must differ from the input")
    except OSError:
        pass
    try:
        fin = open(pin, "rb")  # noqa: SIM115
    except FileNotFoundError:
        raise LogError(f"{pin}: file not found") from None
    except OSError as exc:
        raise LogError(f"{pin}: cannot open: {exc.strerror}") from None
    errors: tuple[type[BaseException], ...] = (EndOfFile, *_read_errors())
    with fin:
        size = fin.seek(0, os.SEEK_END)
        fin.seek(0)
        if fin.read(8) != MCAP_MAGIC:
            raise LogError(f"{pin}: not an MCAP file (no MCAP magic at the start)")
        fin.seek(0)
        reader = StreamReader(fin, emit_chunks=True, record_size_limit=max(size, 1))
        try:
            fout = open(pout, "wb")  # noqa: SIM115
        except OSError as exc:
            raise LogError(f"{pout}: cannot create: {exc.strerror}") from None
        writer = McapWriter(fout, compression=CompressionType.ZSTD)
        started = False
        schema_map: dict[int, int] = {}  # input id -> output id
        channel_map: dict[int, int] = {}
        topics: dict[int, str] = {}
        per_topic: Counter[str] = Counter()
        chunks = bad_chunks = n_meta = n_att = orphans = 0
        t_min: int | None = None
        t_max = 0
        complete = False
        stop_reason = ""
        salvaged = 0

        def start(header: Header | None) -> None:
            nonlocal started
            if not started:
                started = True
                if header is None:
                    writer.start()
                else:
                    writer.start(profile=header.profile, library=header.library)

        def handle(rec: Any) -> None:
            nonlocal orphans, t_min, t_max
            if isinstance(rec, Schema):
                if rec.id not in schema_map:
                    schema_map[rec.id] = writer.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel):
                if rec.id not in channel_map and (rec.schema_id == 0 or rec.schema_id in schema_map):
                    channel_map[rec.id] = writer.register_channel(
                        rec.topic, rec.message_encoding, schema_map.get(rec.schema_id, 0), dict(rec.metadata))
                    topics[rec.id] = rec.topic
            elif isinstance(rec, Message):
                cid = channel_map.get(rec.channel_id)
                if cid is None:
                    orphans += 1
                    return
                writer.add_message(cid, rec.log_time, rec.data, rec.publish_time, rec.sequence)
                per_topic[topics[rec.channel_id]] += 1
                t_min = rec.publish_time if t_min is None else min(t_min, rec.publish_time)
                t_max = max(t_max, rec.publish_time)

        records = reader.records
        try:
            while True:
                try:
                    rec = next(records)
                except StopIteration:
                    break
                except errors as exc:
                    torn = isinstance(exc, EndOfFile | RecordLengthLimitExceeded)  # the record runs past the end
                    why = "the file ends inside it" if torn else _short(exc)
                    stop_reason = f"unreadable record at byte {salvaged} of {size} ({why})"
                    break
                if isinstance(rec, Chunk):
                    start(None)
                    try:
                        inner = breakup_chunk(rec, validate_crc=True)
                    except errors as exc:
                        bad_chunks += 1
                        log.info("%s: skipping unreadable chunk before byte %d: %s", pin, fin.tell(), _short(exc))
                        salvaged = fin.tell()
                        continue
                    chunks += 1
                    for r in inner:
                        handle(r)
                elif isinstance(rec, Header):
                    start(rec)
                elif isinstance(rec, Schema | Channel | Message):
                    start(None)
                    handle(rec)
                elif isinstance(rec, Metadata):
                    start(None)
                    writer.add_metadata(rec.name, dict(rec.metadata))
                    n_meta += 1
                elif isinstance(rec, Attachment):
                    start(None)
                    writer.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
                    n_att += 1
                elif isinstance(rec, DataEnd | Footer):
                    complete = True
                    salvaged = fin.tell()
                    break
                salvaged = fin.tell()
            start(None)
            writer.finish()
        except OSError as exc:
            raise LogError(f"{pout}: write failed: {exc.strerror}") from None
        finally:
            fout.close()
    total = sum(per_topic.values())
    return RecoverResult(
        path_in=str(pin),
        path_out=str(pout),
        messages=total,
        messages_per_topic=dict(per_topic),
        chunks=chunks,
        chunks_unreadable=bad_chunks,
        metadata=n_meta,
        attachments=n_att,
        orphan_messages=orphans,
        complete=complete,
        stop_reason=stop_reason,
        bytes_in=size,
        bytes_salvaged=min(salvaged, size),
        time_range_usec=None if t_min is None else (_usec(t_min), _usec(t_max)),
    )
