"""`companion compare` and `companion report` on a real `sitl fly` session (and on a small session written
with the recorder, without ground truth)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from companion.cli.main import main
from companion.core.frames import Pose, so3_exp
from companion.errors import LogError
from companion.io import log_schema as ls
from companion.io.mcap_log import SessionRecorder
from companion.reporting import compare_runs, error_series, match_times, write_comparison, write_report

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def session(live_session: Path) -> Path:
    """The suite's shared 6 s live session (tests/app/conftest.py)."""
    return live_session


@pytest.mark.slow
def test_compare_a_run_with_itself_is_zero(session: Path, tmp_path: Path):
    cmp = compare_runs(session, session)
    assert cmp.a.keyframes == cmp.b.keyframes == len(cmp.pairs) > 3
    assert cmp.only_a_usec == () and cmp.only_b_usec == ()
    for p in cmp.pairs:
        assert p.time_a_usec == p.time_b_usec
        assert p.position_diff_m == 0.0 and p.rotation_diff_deg == 0.0
        assert p.error_a_m == p.error_b_m and math.isfinite(p.error_a_m)
        assert p.correspondences_a == p.correspondences_b > 0
    assert cmp.published_common == cmp.a.published > 0
    assert cmp.published_max_position_diff_m == 0.0
    d = cmp.diff_stats()
    assert d["position_diff_max_m"] == 0.0 and d["rotation_diff_max_deg"] == 0.0
    # the estimate beats the GPS/IMU telemetry in this scenario
    pub, tel = cmp.a.published_error["position_rmse_m"], cmp.a.telemetry_error["position_rmse_m"]
    assert pub is not None and tel is not None and pub < tel
    files = write_comparison(cmp, tmp_path / "cmp")
    assert files["png"].read_bytes()[:8] == PNG_MAGIC
    js = json.loads(files["json"].read_text())
    assert js["keyframes_matched"] == len(cmp.pairs) and js["difference"]["position_diff_max_m"] == 0.0


@pytest.mark.slow
def test_compare_cli(session: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    assert main(["compare", str(session), str(session), "--out", str(tmp_path / "c")]) == 0
    out = capsys.readouterr().out
    assert "matched keyframes" in out and "position max 0 m" in out
    assert (tmp_path / "c" / "compare.json").is_file() and (tmp_path / "c" / "compare.png").is_file()


@pytest.mark.slow
def test_report_writes_html_summary_and_figures(session: Path, tmp_path: Path):
    r = write_report(session, tmp_path / "rep")
    assert set(r.figures) >= {"path3d", "error", "health", "latency", "detections", "keyframes"}
    for p in r.figures.values():
        assert p.is_file() and p.read_bytes()[:8] == PNG_MAGIC
    page = r.html.read_text()
    assert page.count("data:image/png;base64,") == len(r.figures)  # self-contained
    assert "Inspection flight report" in page and "TRACKING" in page
    s = json.loads(r.summary_json.read_text())
    assert s["keyframes"] > 3 and s["published_estimates"] > 30 and s["has_groundtruth"] is True
    pub = s["error_vs_groundtruth"]["published"]
    assert 0.0 < pub["position_rmse_m"] < 1.0
    assert s["keyframe_latency_ms"]["p50"] > 0
    assert s["correspondences_per_keyframe"]["mean"] > s["correspondences_per_keyframe"]["min_required"]
    assert s["health_events"][-1]["state"] == "TRACKING"
    assert 10.0 < s["publish_rate_hz"] <= 31.0  # the report measures the steady loop (its speed is no test's business)
    assert s["figures"]["error"] == "error.png"


@pytest.mark.slow
def test_bad_logs_fail_in_one_line(session: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    data = session.read_bytes()
    trunc = tmp_path / "trunc.mcap"
    trunc.write_bytes(data[: len(data) - 1000])
    foreign = tmp_path / "foreign.mcap"
    foreign.write_bytes(b"\x00" * 100)
    for p in (trunc, foreign):
        with pytest.raises(LogError):
            write_report(p, tmp_path / "r")
        with pytest.raises(LogError):
            compare_runs(session, p)
        for argv in (["report", str(p), "--out", str(tmp_path / "r")], ["compare", str(session), str(p)]):
            capsys.readouterr()
            assert main(argv) == 1
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and err[0].startswith(f"companion {argv[0]}: error:") and str(p) in err[0]


def _session_without_groundtruth(path: Path) -> None:
    """A 3 s session from a drone with no ground truth: telemetry, published estimates with covariance,
    keyframes and health, written with the real recorder."""
    t0 = 5_000_000
    with SessionRecorder(path) as rec:
        rec.log_scene(
            ls.TOPIC_SCENE_TURBINE,
            t0,
            np.array([[60, 20, 0], [60, 20, -78], [56, 18, -80], [56, 18, -125], [56, 58, -60], [56, -20, -60]], float),
        )
        rec.log_health(t0, "WAITING_FOR_TURBINE", 0.0, "autopilot link up")
        rec.log_health(t0 + 1_000_000, "TRACKING", 90.0, "turbine found")
        rec.log_health(t0 + 2_500_000, "DEGRADED", 40.0, "turbine out of view")
        for k in range(90):
            t = t0 + k * 33_333
            T = Pose(so3_exp(np.array([0.0, 0.0, 0.01 * k])), np.array([0.1 * k, 0.0, -10.0]))
            rec.log_pose(ls.TOPIC_POSE_TELEMETRY, t, T)
            if k >= 30:
                rec.log_pose(ls.TOPIC_POSE_PUBLISHED, t, T)
                cov = np.zeros(21)
                cov[[0, 6, 11]] = 0.01 * (1 + k / 90)
                rec.log_estimate_sent(t, T.t, (0.0, 0.0, 0.01 * k), cov, 0)
            if k % 5 == 0:
                rec.log_pose(ls.TOPIC_POSE_OPTIMISED, t, T)
                rec.log_keyframe(t, k // 5, T, T, {"points": 3, "lines": 20 + k}, 40.0 + k % 7, {"cnn": 20.0})


def test_report_without_groundtruth_shows_covariance(tmp_path: Path):
    log = tmp_path / "s.mcap"
    _session_without_groundtruth(log)
    r = write_report(log, tmp_path / "rep")
    assert r.figures["error"].name == "covariance.png"
    assert "keyframes" not in r.figures  # no camera frames in this log
    s = r.summary
    assert s["has_groundtruth"] is False and s["error_vs_groundtruth"] is None
    assert s["keyframes"] == 18 and s["published_estimates"] == 60
    assert s["published_position_std_m"]["median"] == pytest.approx(np.sqrt(3 * 0.01 * (1 + 59.5 / 90)), rel=0.05)
    assert s["health_seconds"]["TRACKING"] == pytest.approx(1.5, abs=1e-6)
    assert s["keyframe_latency_ms"]["p50"] == pytest.approx(43.0, abs=1.0)
    assert "Published covariance over time" in r.html.read_text()


def test_error_series_interpolates_ground_truth():
    from companion.reporting import Track

    gt = Track.of(
        [0, 100, 200],
        [
            Pose(np.eye(3), np.array([0.0, 0, 0])),
            Pose(np.eye(3), np.array([1.0, 0, 0])),
            Pose(so3_exp(np.array([0, 0, 0.2])), np.array([2.0, 0, 0])),
        ],
    )
    est = Track.of(
        [50, 150, 300],
        [
            Pose(np.eye(3), np.array([0.5, 1.0, 0])),
            Pose(np.eye(3), np.array([1.5, 0, 0])),
            Pose(np.eye(3), np.zeros(3)),
        ],
    )
    e = error_series(gt, est)
    assert e.time_usec.tolist() == [50, 150]  # 300 is past the ground truth
    assert e.position_m == pytest.approx([1.0, 0.0])
    assert e.rotation_deg == pytest.approx([0.0, np.degrees(0.1)])


def test_match_times_is_mutual_nearest_within_tolerance():
    ta = np.array([0, 100, 200, 1000], dtype=np.int64)
    tb = np.array([5, 190, 210, 5000], dtype=np.int64)
    assert match_times(ta, tb, 20) == [(0, 0), (2, 1)]
