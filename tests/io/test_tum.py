"""TUM export of session logs, read back with evo."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from evo.core import metrics, sync
from evo.tools.file_interface import read_tum_trajectory_file

from companion.cli.main import main as companion_main
from companion.core.frames import Pose, euler_rpy_from_rotation, so3_exp
from companion.errors import LogError
from companion.io import log_schema as ls
from companion.io.mcap_log import SessionRecorder
from companion.io.tum import export_tum, make_trajectory, tum_lines

T0 = 1_700_000_000_123_456


def _truth(k: int) -> Pose:
    a = 0.05 * k
    return Pose(so3_exp([0.02 * np.sin(a), -0.03, a]), [40.0 * np.cos(a), 40.0 * np.sin(a), -60.0 - 0.1 * k])


def _offset(T: Pose, dx: float) -> Pose:
    return Pose(T.R, T.t + [dx, 0.0, 0.0])


def _write(path: Path, n: int = 60, published: bool = True) -> None:
    with SessionRecorder(path) as rec:
        for k in range(n):
            t = T0 + k * 100_000
            rec.log_groundtruth(t, _truth(k))
            rec.log_pose(ls.TOPIC_POSE_TELEMETRY, t, _offset(_truth(k), 2.0))  # GPS 2 m off in north
            if published:
                rec.log_pose(ls.TOPIC_POSE_PUBLISHED, t + 20_000, _offset(_truth(k), 0.1))
            T = _offset(_truth(k), 0.3)
            rec.log_estimate_sent(t + 20_000, T.t, euler_rpy_from_rotation(T.R), np.full(21, np.nan), 0)
            if k % 10 == 0:
                rec.log_pose(ls.TOPIC_POSE_OPTIMISED, t, _truth(k))


def _check_poses(traj_file: Path, times_usec: np.ndarray, poses: list[Pose]) -> None:
    traj = read_tum_trajectory_file(str(traj_file))
    np.testing.assert_allclose(traj.timestamps, times_usec / 1e6, rtol=0, atol=1e-7)
    np.testing.assert_allclose(traj.positions_xyz, np.array([p.t for p in poses]), atol=1e-6)
    q_evo = traj.orientations_quat_wxyz  # evo converts the file's x y z w to w x y z
    q_ref = np.array([p.q_wxyz for p in poses])
    np.testing.assert_allclose(np.abs(np.sum(q_evo * q_ref, axis=1)), 1.0, atol=1e-9)


def test_export_writes_evo_readable_trajectories(tmp_path: Path) -> None:
    log = tmp_path / "s.mcap"
    _write(log)
    res = export_tum(log, tmp_path / "tum")
    assert list(res.files) == ["groundtruth", "telemetry", "estimate", "optimised", "groundtruth_at_telemetry",
                               "groundtruth_at_estimate"]
    assert res.counts == {"groundtruth": 60, "telemetry": 60, "estimate": 60, "optimised": 6,
                          "groundtruth_at_telemetry": 60, "groundtruth_at_estimate": 59}  # the last is past the truth
    # the ground truth at each estimate's time (20 ms after a truth sample: lerp at 0.2)
    gt_at = read_tum_trajectory_file(str(res.files["groundtruth_at_estimate"]))
    np.testing.assert_allclose(gt_at.timestamps, (T0 + np.arange(59) * 100_000 + 20_000) / 1e6, rtol=0, atol=1e-7)
    want = np.array([0.8 * _truth(k).t + 0.2 * _truth(k + 1).t for k in range(59)])
    np.testing.assert_allclose(gt_at.positions_xyz, want, atol=1e-6)
    assert set(res.evo_commands) == {"telemetry", "estimate"} and res.time_origin_usec == 0
    t = T0 + np.arange(60) * 100_000
    _check_poses(res.files["groundtruth"], t, [_truth(k) for k in range(60)])
    _check_poses(res.files["telemetry"], t, [_offset(_truth(k), 2.0) for k in range(60)])
    _check_poses(res.files["estimate"], t + 20_000, [_offset(_truth(k), 0.1) for k in range(60)])
    _check_poses(res.files["optimised"], t[::10], [_truth(k) for k in range(0, 60, 10)])
    # evo's APE on the exported pair: the published estimate is 0.1 m off, the telemetry 2 m.
    gt = read_tum_trajectory_file(str(res.files["groundtruth"]))
    for name, err in (("estimate", 0.1), ("telemetry", 2.0)):
        est = read_tum_trajectory_file(str(res.files[name]))
        ref, est = sync.associate_trajectories(gt, est, max_diff=0.05)
        ape = metrics.APE(metrics.PoseRelation.translation_part)
        ape.process_data((ref, est))
        assert ape.get_statistic(metrics.StatisticsType.rmse) == pytest.approx(err, abs=1e-5)


def test_estimate_falls_back_to_mavlink_records(tmp_path: Path) -> None:
    log = tmp_path / "s.mcap"
    _write(log, n=20, published=False)
    res = export_tum(log, tmp_path / "tum")
    t = T0 + np.arange(20) * 100_000 + 20_000
    _check_poses(res.files["estimate"], t, [_offset(_truth(k), 0.3) for k in range(20)])


def test_trajectory_is_sorted_and_deduplicated() -> None:
    poses = [Pose(np.eye(3), [float(k), 0.0, 0.0]) for k in range(4)]
    tr = make_trajectory("x", [30, 10, 20, 10], poses)
    assert tr.times_usec.tolist() == [10, 20, 30] and [p.t[0] for p in tr.poses] == [3.0, 2.0, 0.0]
    assert tum_lines(make_trajectory("x", [1_000_001], [poses[1]])) == [
        "1.000001 1.000000 0.000000 0.000000 0.000000000 0.000000000 0.000000000 1.000000000"
    ]


def test_export_command_and_empty_log(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "s.mcap"
    _write(log, n=5)
    assert companion_main(["export", str(log), "--tum", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    assert "groundtruth.tum: 5 poses" in out
    assert f"evo_ape tum {tmp_path / 'out' / 'groundtruth_at_estimate.tum'}" in out
    assert companion_main(["export", str(log), "--tum", str(tmp_path / "o2"), "--time-origin-usec", str(T0)]) == 0
    assert read_tum_trajectory_file(str(tmp_path / "o2" / "groundtruth.tum")).timestamps[1] == pytest.approx(0.1)
    assert read_tum_trajectory_file(str(tmp_path / "out" / "estimate.tum")).num_poses == 5
    empty = tmp_path / "empty.mcap"
    with SessionRecorder(empty) as rec:
        rec.log_health(T0, "WAITING", 0.0, "no telemetry")
    with pytest.raises(LogError, match="no pose topics"):
        export_tum(empty, tmp_path / "none")
