"""`companion replay` on a real `sitl fly` session (mock PX4 over MAVLink, camera stream, `companion run` as a
subprocess, oracle perception): the replay reproduces the live keyframes, is deterministic, writes a readable
session; bad logs give one-line errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from companion.app.replay import ReplayResult, replay_session
from companion.cli.main import main
from companion.errors import LogError
from companion.io import log_schema as ls
from companion.io.mcap_read import read_session

#: Measured on the CI scenario: 6e-14 m / 6e-14 deg (inputs round-trip through protobuf doubles).
KEYFRAME_TOL_M = 1e-9
KEYFRAME_TOL_DEG = 1e-9


@pytest.fixture(scope="module")
def session(live_session: Path) -> Path:
    """The suite's shared 6 s live session (tests/app/conftest.py)."""
    return live_session


@pytest.fixture(scope="module")
def replays(session: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[ReplayResult, ReplayResult]:
    d = tmp_path_factory.mktemp("replays")
    return replay_session(session, d / "a.mcap"), replay_session(session, d / "b.mcap")


@pytest.mark.slow
def test_replay_reproduces_the_live_keyframes(replays: tuple[ReplayResult, ReplayResult]):
    r = replays[0].reproduction
    assert r.keyframes_recorded > 5
    assert r.keyframe_set_equal, (r.keyframes_only_recorded, r.keyframes_only_replayed)
    assert r.keyframe_max_position_diff_m <= KEYFRAME_TOL_M
    assert r.keyframe_max_rotation_diff_deg <= KEYFRAME_TOL_DEG
    assert r.within(KEYFRAME_TOL_M, KEYFRAME_TOL_DEG)
    # published estimates also depend on when keyframes completed relative to the ticks: a looser check
    assert r.published_recorded > 50
    assert r.published_common >= 0.95 * r.published_recorded
    # a keyframe that completed a tick earlier or later moves the published pose by one correction step
    # (0.07 m seen once in a full-suite run); the keyframes themselves are checked to 1e-9 above
    assert r.published_max_position_diff_m < 0.15
    assert replays[0].config_differences == ()
    assert replays[0].messages_dropped == 0


@pytest.mark.slow
def test_two_replays_give_identical_estimates(replays: tuple[ReplayResult, ReplayResult]):
    a, b = replays
    assert len(a.keyframes) == len(b.keyframes) > 5
    for x, y in zip(a.keyframes, b.keyframes, strict=True):
        assert x.time_usec == y.time_usec
        assert np.array_equal(x.T_world_body.t, y.T_world_body.t)
        assert np.array_equal(x.T_world_body.R, y.T_world_body.R)
        assert (x.n_points, x.n_lines) == (y.n_points, y.n_lines)
    assert len(a.published) == len(b.published) > 50
    for p, q in zip(a.published, b.published, strict=True):
        assert p.time_usec == q.time_usec and p.reset_counter == q.reset_counter
        assert np.array_equal(p.T_world_body.t, q.T_world_body.t)
    assert a.health_events == b.health_events


@pytest.mark.slow
def test_replay_log_has_the_live_topics_and_its_estimates(session: Path, replays: tuple[ReplayResult, ReplayResult]):
    r = replays[0]
    live, rep = read_session(session), read_session(r.out_path)
    for topic in (
        ls.TOPIC_CAMERA_IMAGE,
        ls.TOPIC_POSE_TELEMETRY,
        ls.TOPIC_POSE_GROUNDTRUTH,
        ls.TOPIC_KEYFRAME,
        ls.TOPIC_POSE_OPTIMISED,
        ls.TOPIC_CNN_HEATMAPS,
        ls.TOPIC_SEARCH_ANNOTATIONS,
        ls.TOPIC_POSE_PUBLISHED,
        ls.TOPIC_ESTIMATE_SENT,
        ls.TOPIC_HEALTH,
        ls.TOPIC_SCENE_TURBINE,
    ):
        assert rep.message_counts.get(topic, 0) > 0, topic
    assert rep.message_counts[ls.TOPIC_CAMERA_IMAGE] == live.message_counts[ls.TOPIC_CAMERA_IMAGE]
    assert rep.message_counts[ls.TOPIC_POSE_TELEMETRY] == live.message_counts[ls.TOPIC_POSE_TELEMETRY]
    assert [k.time_usec for k in rep.keyframes] == [k.time_usec for k in r.keyframes]
    for rec, kf in zip(rep.keyframes, r.keyframes, strict=True):
        assert rec.T_world_body_optimised is not None
        assert rec.T_world_body_optimised.is_close(kf.T_world_body, 1e-12, 1e-12)
    # the recorded images are passed through byte for byte
    assert [i.data for i in rep.images[ls.TOPIC_CAMERA_IMAGE]] == [i.data for i in live.images[ls.TOPIC_CAMERA_IMAGE]]
    assert rep.metadata["turbine_loc"]["app"] == "companion replay"
    assert rep.metadata["replay"]["source_log"] == str(session)
    assert set(rep.metadata["config"]) == set(live.metadata["config"])


@pytest.mark.slow
def test_replay_with_another_config_reports_the_difference(
    session: Path, replays: tuple[ReplayResult, ReplayResult], tmp_path: Path
):
    cfg = session.parent / "companion.toml"
    changed = tmp_path / "changed.toml"
    text = cfg.read_text()  # fewer samples on the tower line:
    if "[search]\n" in text:
        text = text.replace("[search]\n", "[search]\ns_tower = 10\n", 1)
    else:
        text += "\n[search]\ns_tower = 10\n"
    changed.write_text(text)
    r = replay_session(session, tmp_path / "c.mcap", changed)
    assert r.config_differences == ("search",)
    assert r.config_path == str(changed)
    assert len(r.keyframes) > 5
    base = {k.time_usec: k.n_lines for k in replays[0].keyframes}
    common = [k for k in r.keyframes if k.time_usec in base]
    assert common and sum(k.n_lines for k in common) < sum(base[k.time_usec] for k in common)


@pytest.mark.slow
def test_replay_cli(session: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    assert main(["replay", str(session), "--out", str(tmp_path / "r.mcap")]) == 0
    out = capsys.readouterr().out
    assert "same set" in out and "keyframes" in out
    assert (tmp_path / "r.mcap").is_file()


@pytest.mark.slow
def test_truncated_and_corrupt_logs_fail_in_one_line(session: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    data = session.read_bytes()
    trunc = tmp_path / "trunc.mcap"
    trunc.write_bytes(data[: len(data) // 2])
    corrupt = tmp_path / "corrupt.mcap"
    bad = bytearray(data)
    mid = len(bad) // 3
    bad[mid : mid + 512] = bytes(b ^ 0x5A for b in bad[mid : mid + 512])
    corrupt.write_bytes(bytes(bad))
    for p in (trunc, corrupt):
        with pytest.raises(LogError) as exc:
            replay_session(p, tmp_path / "out.mcap")
        assert str(p) in str(exc.value) and "\n" not in str(exc.value)
        capsys.readouterr()
        assert main(["replay", str(p), "--out", str(tmp_path / "out2.mcap")]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("companion replay: error:") and str(p) in err[0]


def test_foreign_file_is_a_log_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    junk = tmp_path / "foreign.mcap"
    junk.write_bytes(b"not an mcap file at all\n" * 10)
    with pytest.raises(LogError, match="not an MCAP file"):
        replay_session(junk, tmp_path / "o.mcap")
    assert main(["replay", str(junk), "--out", str(tmp_path / "o.mcap")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not an MCAP file" in err[0]


def test_mcap_that_is_not_a_session_is_a_log_error(tmp_path: Path):
    from mcap.writer import Writer

    p = tmp_path / "other.mcap"
    with p.open("wb") as fh:
        w = Writer(fh)
        w.start()
        w.add_metadata("something", {"k": "v"})
        w.finish()
    with pytest.raises(LogError, match="not a turbine-loc session"):
        replay_session(p, tmp_path / "o.mcap")


def test_replay_refuses_to_overwrite_its_input(tmp_path: Path):
    from companion.io.mcap_log import SessionRecorder

    p = tmp_path / "s.mcap"
    with SessionRecorder(p):
        pass
    with pytest.raises(LogError, match="must not overwrite"):
        replay_session(p, p)
