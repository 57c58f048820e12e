"""Session reader: streaming and topic filters, unknown channels, truncated / corrupt / foreign files
(one-line LogError, never a traceback), recovery of torn files, and the log-recover command."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from companion.cli.main import main as companion_main
from companion.core.frames import Pose
from companion.errors import LogError
from companion.io import log_schema as ls
from companion.io.mcap_log import RecorderConfig, SessionRecorder
from companion.io.mcap_read import iter_messages, read_metadata, read_session, recover

T0 = 5_000_000


def _pose(k: int) -> Pose:
    return Pose(np.eye(3), [0.1 * k, 2.0, -30.0])


def _write_session(path: Path, seconds: float = 3.0) -> int:
    """30 Hz poses, 2 Hz images, 1 Hz health; data-time chunks every 0.5 s. Returns the pose count."""
    n = int(seconds * 30)
    img = np.zeros((48, 64, 3), np.uint8)
    with SessionRecorder(path, RecorderConfig(fsync=False)) as rec:
        rec.add_metadata("config", {"k": "v"})
        for k in range(n):
            t = T0 + round(k * 1e6 / 30)
            rec.log_pose(ls.TOPIC_POSE_TELEMETRY, t, _pose(k))
            if k % 15 == 0:
                img[:] = (k * 7) % 256
                rec.log_image(ls.TOPIC_CAMERA_IMAGE, t, img)
            if k % 30 == 0:
                rec.log_health(t, "TRACKING", 80.0, f"k={k}")
    return n


@pytest.fixture(scope="module")
def session_file(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int]:
    path = tmp_path_factory.mktemp("read") / "session.mcap"
    return path, _write_session(path)


def _assert_one_line_log_error(exc: pytest.ExceptionInfo[LogError], path: Path) -> None:
    msg = str(exc.value)
    assert str(path) in msg and "\n" not in msg, msg


def test_iter_messages_filters_topics_and_orders_by_time(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    with SessionRecorder(path) as rec:
        # Out of order across and within topics (replayed sources, late telemetry).
        for t in (30, 10, 20):
            rec.log_pose(ls.TOPIC_POSE_TELEMETRY, T0 + t, _pose(t))
        for t in (25, 15):
            rec.log_health(T0 + t, "OK", 100, "")
    recs = list(iter_messages(path))
    # The static enu->ned /tf is stamped with the first message handed to the recorder (t=30).
    assert [(r.topic, r.time_usec - T0) for r in recs] == [
        (ls.TOPIC_POSE_TELEMETRY, 10), (ls.TOPIC_HEALTH, 15), (ls.TOPIC_POSE_TELEMETRY, 20), (ls.TOPIC_HEALTH, 25),
        (ls.TOPIC_TF, 30), (ls.TOPIC_POSE_TELEMETRY, 30)]
    poses = list(iter_messages(path, topics=[ls.TOPIC_POSE_TELEMETRY]))
    assert [r.time_usec - T0 for r in poses] == [10, 20, 30]
    assert all(isinstance(r, ls.PoseRecord) and r.pose.t[0] == pytest.approx(0.1 * (r.time_usec - T0)) for r in poses)
    s = read_session(path, topics=[ls.TOPIC_HEALTH])
    assert s.topics == (ls.TOPIC_HEALTH,) and [h.time_usec - T0 for h in s.health] == [15, 25]


def _write_foreign(path: Path, with_our_metadata: bool, version: str = ls.FORMAT_VERSION) -> None:
    """A file written with the plain mcap writer: one of our channels, an unknown JSON channel, a channel
    with a Foxglove schema name but the wrong message encoding, and a schemaless one."""
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
    from mcap.writer import Writer
    from mcap_protobuf.schema import build_file_descriptor_set

    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="someone-else")
        if with_our_metadata:
            w.add_metadata(ls.SESSION_METADATA_NAME, {"format": ls.SESSION_FORMAT, "format_version": version})
        pose_schema = w.register_schema("foxglove.PoseInFrame", "protobuf",
                                        build_file_descriptor_set(PoseInFrame).SerializeToString())
        acme = w.register_schema("acme.Battery", "jsonschema", b"{}")
        ours = w.register_channel(ls.TOPIC_POSE_TELEMETRY, "protobuf", pose_schema)
        other = w.register_channel("/acme/battery", "json", acme)
        wrong = w.register_channel("/acme/pose_json", "json", w.register_schema("foxglove.PoseInFrame", "jsonschema",
                                                                                  b"{}"))
        raw = w.register_channel("/acme/raw", "cbor", 0)
        msg = PoseInFrame(frame_id="ned")
        msg.pose.orientation.w = 1.0
        msg.pose.position.x = 4.0
        for k in range(3):
            t = (T0 + k) * 1000
            w.add_message(ours, t, msg.SerializeToString(), t)
            w.add_message(other, t, json.dumps({"volts": 15.2}).encode(), t)
            w.add_message(wrong, t, b"{}", t)
            w.add_message(raw, t, b"\x00", t)
        w.finish()


def test_unknown_channels_are_ignored(tmp_path: Path) -> None:
    path = tmp_path / "mixed.mcap"
    _write_foreign(path, with_our_metadata=True)
    s = read_session(path)
    assert s.message_counts == {ls.TOPIC_POSE_TELEMETRY: 3}
    assert s.ignored_topics == ("/acme/battery", "/acme/pose_json", "/acme/raw")
    assert s.poses[ls.TOPIC_POSE_TELEMETRY][0].pose.t[0] == 4.0


def test_foreign_files_are_refused_in_one_line(tmp_path: Path) -> None:
    cases = {
        "notes.mcap": b"just some text, not a log\n" * 10,
        "empty.mcap": b"",
        "photo.mcap": b"\x89PNG\r\n\x1a\n" + bytes(100),
    }
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(LogError, match="not an MCAP file") as exc:
            read_session(tmp_path / name)
        _assert_one_line_log_error(exc, tmp_path / name)
        with pytest.raises(LogError, match="not an MCAP file"):
            recover(tmp_path / name, tmp_path / "out.mcap")
    other = tmp_path / "other.mcap"
    _write_foreign(other, with_our_metadata=False)
    with pytest.raises(LogError, match="not a turbine-loc session") as exc:
        read_session(other)
    _assert_one_line_log_error(exc, other)
    future = tmp_path / "future.mcap"
    _write_foreign(future, with_our_metadata=True, version="3")
    with pytest.raises(LogError, match="format version '3' not supported"):
        read_session(future)
    with pytest.raises(LogError, match="file not found"):
        read_session(tmp_path / "missing.mcap")


def test_truncated_files_are_refused_and_recovered_as_a_prefix(session_file: tuple[Path, int], tmp_path: Path) -> None:
    path, n = session_file
    data = path.read_bytes()
    full = read_session(path)
    ref_times, _ = full.pose_track(ls.TOPIC_POSE_TELEMETRY)
    assert len(ref_times) == n
    # Footer = opcode(1) length(8) summary_start(8) summary_offset_start(8) crc(4), then the magic (8).
    summary_start = int.from_bytes(data[-37 + 9 : -37 + 17], "little")
    data_end = summary_start - 13  # the DataEnd record (1 + 8 + 4 bytes) precedes the summary
    salvaged = []
    for frac in (0.03, 0.15, 0.3, 0.45, 0.6, 0.75, 0.9, 0.97, 0.999):
        cut = tmp_path / f"cut_{frac}.mcap"
        cut.write_bytes(data[: int(len(data) * frac)])
        with pytest.raises(LogError, match="truncated") as exc:
            read_session(cut)
        _assert_one_line_log_error(exc, cut)
        fixed = tmp_path / f"fixed_{frac}.mcap"
        res = recover(cut, fixed)
        assert res.complete == (len(cut.read_bytes()) >= summary_start) and res.chunks_unreadable == 0
        assert res.complete or res.bytes_salvaged <= data_end
        s = read_session(fixed)  # the recovered copy is a clean, indexed session
        times, poses = s.pose_track(ls.TOPIC_POSE_TELEMETRY)
        np.testing.assert_array_equal(times, ref_times[: len(times)])  # a prefix: no gaps, no damage
        assert all(p.is_close(_pose(k), 1e-12, 1e-12) for k, p in enumerate(poses))
        assert res.messages == sum(s.message_counts.values())
        if res.messages:
            assert s.metadata["config"] == {"k": "v"}
        salvaged.append(len(times))
    assert salvaged == sorted(salvaged) and salvaged[0] == 0 and salvaged[-1] >= n - 16
    res = recover(path, tmp_path / "copy.mcap")  # a complete file is copied whole
    assert res.complete and res.stop_reason == "" and res.messages == sum(full.message_counts.values())


def test_corrupt_chunk_is_refused_and_skipped_by_recovery(session_file: tuple[Path, int], tmp_path: Path) -> None:
    from mcap.reader import make_reader

    path, n = session_file
    data = bytearray(path.read_bytes())
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None and len(summary.chunk_indexes) >= 4
    ci = summary.chunk_indexes[2]
    pos = ci.chunk_start_offset + ci.chunk_length - 20  # inside the compressed payload
    data[pos] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(LogError, match="corrupt") as exc:
        read_session(bad)
    _assert_one_line_log_error(exc, bad)
    res = recover(bad, tmp_path / "fixed.mcap")
    assert res.chunks_unreadable == 1 and res.complete
    times, _ = read_session(tmp_path / "fixed.mcap").pose_track(ls.TOPIC_POSE_TELEMETRY)
    assert 0 < len(times) < n
    # Exactly the poses of the damaged chunk are missing (read that chunk from the intact file).
    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk, Message
    from mcap.stream_reader import breakup_chunk

    with open(path, "rb") as fh:
        fh.seek(ci.chunk_start_offset + 9)
        inner = breakup_chunk(Chunk.read(ReadDataStream(fh)))
    pose_channel = next(c.id for c in summary.channels.values() if c.topic == ls.TOPIC_POSE_TELEMETRY)
    lost = {m.publish_time // 1000 for m in inner if isinstance(m, Message) and m.channel_id == pose_channel}
    ref, _ = read_session(path).pose_track(ls.TOPIC_POSE_TELEMETRY)
    assert lost and sorted(set(ref.tolist()) - lost) == times.tolist()


def test_random_damage_never_escapes_as_a_traceback(session_file: tuple[Path, int], tmp_path: Path) -> None:
    path, _ = session_file
    data = path.read_bytes()
    ref = read_session(path).pose_track(ls.TOPIC_POSE_TELEMETRY)[0].tolist()
    rng = np.random.default_rng(6)
    outcomes = {"read": 0, "refused": 0, "salvaged": 0}
    for i, pos in enumerate(rng.integers(8, len(data) - 8, size=30)):
        d = bytearray(data)
        d[pos : pos + 4] = rng.integers(0, 256, 4, dtype=np.uint8).tobytes()
        p = tmp_path / f"damaged_{i}.mcap"
        p.write_bytes(bytes(d))
        try:
            s = read_session(p)
            outcomes["read"] += 1  # e.g. damage in a message index or statistics that reading does not need
            assert s.pose_track(ls.TOPIC_POSE_TELEMETRY)[0].tolist() == ref  # chunk CRCs guard the data
        except LogError as exc:
            assert str(p) in str(exc) and "\n" not in str(exc)
            outcomes["refused"] += 1
        res = recover(p, tmp_path / f"recovered_{i}.mcap")  # salvage never raises on damage
        try:
            read_session(tmp_path / f"recovered_{i}.mcap")  # and writes a well-formed file
            outcomes["salvaged"] += res.messages > 0
        except LogError as exc:
            assert "not a turbine-loc session" in str(exc)  # damage hit the header or the metadata record
    print(f"\n30 random 4-byte damages: {outcomes}")
    assert outcomes["refused"] > 0 and outcomes["salvaged"] > 20


def test_read_metadata_checks_the_file(session_file: tuple[Path, int]) -> None:
    path, _ = session_file
    meta = read_metadata(path)
    assert meta["config"] == {"k": "v"} and meta[ls.SESSION_METADATA_NAME]["format"] == ls.SESSION_FORMAT


def test_log_recover_and_export_commands(session_file: tuple[Path, int], tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    path, n = session_file
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    assert companion_main(["log-recover", str(cut), "--out", str(tmp_path / "fixed.mcap")]) == 0
    out = capsys.readouterr().out
    assert "recovered" in out and "input ended early" in out and ls.TOPIC_POSE_TELEMETRY in out
    assert companion_main(["log-recover", str(cut)]) == 0  # default output name
    assert (tmp_path / "cut.recovered.mcap").exists()
    capsys.readouterr()
    # A damaged file given to a reading command: one line on stderr, exit 1, no traceback.
    assert companion_main(["export", str(cut), "--tum", str(tmp_path / "tum")]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "truncated" in err and str(cut) in err and "Traceback" not in err
