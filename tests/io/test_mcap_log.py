"""Session recorder: every channel written to a real MCAP file and read back, Foxglove schemas,
metadata, drop-not-block on a stalled disk, and kill -9 crash recovery with bounded loss."""

from __future__ import annotations

import io
import json
import logging
import math
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from companion.core.frames import Pose, rotation_angle_rad, rotation_from_euler_rpy, so3_exp
from companion.core.heatmaps import N_CHANNELS
from companion.core.skeleton import LINES
from companion.errors import LogError, ValidationError
from companion.io import log_schema as ls
from companion.io.mcap_log import (
    HEATMAP_PALETTE,
    ImageFormat,
    RecorderConfig,
    SessionRecorder,
    colourise_heatmaps,
)
from companion.io.mcap_read import list_channels, read_session, recover

T0 = 1_700_000_000_000_000  # a realistic epoch in microseconds
POSE_TOPICS = (ls.TOPIC_POSE_TELEMETRY, ls.TOPIC_POSE_TELEMETRY_FRAME, ls.TOPIC_POSE_TELEMETRY_RAW,
               ls.TOPIC_POSE_OPTIMISED, ls.TOPIC_POSE_PUBLISHED, ls.TOPIC_POSE_RECEIVED)


def _pose(k: int) -> Pose:
    return Pose(so3_exp([0.01 * k, -0.2, 0.3 + 0.001 * k]), [10.0 + k, -5.0, -40.0 - 0.5 * k])


def _test_image(h: int = 120, w: int = 160) -> np.ndarray:
    """Smooth RGB test image (compresses like a real frame, unlike noise)."""
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.stack([xx * 255 // w, yy * 255 // h, (xx + yy) * 255 // (w + h)], axis=-1).astype(np.uint8)
    cv2.line(img, (w // 2, h), (w // 2, h // 4), (230, 230, 230), 3)
    return img


def _heatmaps(h: int = 30, w: int = 40) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    st = np.zeros((N_CHANNELS, h, w), np.float32)
    for c in range(N_CHANNELS):
        cx, cy = 4 + 5 * c, 3 + 3 * c
        st[c] = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / 8.0)
    return st


def test_round_trip_every_channel(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    img = _test_image()
    ok, jpg = cv2.imencode(".jpg", img[:, :, ::-1])
    jpeg_bytes = bytes(jpg)
    hm = _heatmaps()
    pred = np.array([[10.0, 20.0], [30.5, 40.25], [159.0, 119.0]])
    meas = pred + [[1.0, -1.0], [0.5, 0.5], [-2.0, 0.0]]
    poly = np.array([[0.0, 0.0], [80.0, 60.0], [159.0, 0.0]])
    skel = np.array([[60, 20, 0], [60, 20, -78], [56, 19, -80], [56, 19, -125], [56, 58, -58], [56, -20, -58.0]])
    path_m = np.array([[0, 0, -10], [5, 0, -20], [10, 5, -30.0]])
    cov = np.arange(21, dtype=float) * 0.01
    cov[3] = np.nan  # MAVLink allows NaN ("unknown"); JSON has none: must come back as NaN
    cfg = RecorderConfig(heatmap_format=ImageFormat.PNG)
    K = np.array([[457.0, 0.0, 319.5], [0.0, 457.0, 239.5], [0.0, 0.0, 1.0]])
    with SessionRecorder(path, cfg) as rec:
        for k in range(3):
            t = T0 + k * 500_000
            assert rec.log_image(ls.TOPIC_CAMERA_IMAGE, t, img if k != 1 else jpeg_bytes)
            assert rec.log_heatmaps(ls.TOPIC_CNN_HEATMAPS, t, hm)
            assert rec.log_heatmaps(ls.TOPIC_CNN_PRIOR, t, hm * 0.5)
            assert rec.log_camera_calibration(t, 640, 480, K, (0.1, -0.05, 0.0, 0.0, 0.01))
            assert rec.log_camera_calibration(t, 320, 240, K / 2, topic=ls.TOPIC_CNN_CALIBRATION, scale=1.0)
            assert rec.log_annotations(ls.TOPIC_SEARCH_ANNOTATIONS, t, pred, meas, [poly])
            assert rec.log_annotations(ls.TOPIC_HEATMAP_ANNOTATIONS, t, pred / 2, meas / 2, uv_scale=1.0)
            for topic in POSE_TOPICS:
                assert rec.log_pose(topic, t, _pose(k))
            assert rec.log_text(t, logging.WARNING, "companion.test", f"warning {k}")
            cov6 = np.diag([0.25] * 3 + [1e-4] * 3)
            assert rec.log_pose_error(ls.TOPIC_ERROR_ESTIMATE, t, _pose(k), _pose(k + 1), cov6)
            assert rec.log_pose_error(ls.TOPIC_ERROR_TELEMETRY, t, _pose(k), _pose(k))
            assert rec.log_groundtruth(t, _pose(k + 10))
            assert rec.log_transform(t, _pose(k), ls.FRAME_NED, ls.FRAME_BODY)
            assert rec.log_scene(ls.TOPIC_SCENE_TURBINE, t, skeleton_points_m=skel)
            assert rec.log_scene(ls.TOPIC_SCENE_PATH, t, path_m=path_m[: k + 1])
            assert rec.log_scene(ls.TOPIC_SCENE_PATHS, t, paths_m={"groundtruth": path_m, "published": path_m[:2]})
            assert rec.log_health(t, "TRACKING", 87.5, "3 points, 12 lines")
            assert rec.log_diagnostics(t, "timing", {"cnn_ms": 40.5, "queue": 2, "ok": True, "bad": float("inf")})
            assert rec.log_estimate_sent(t, [1.0, 2.0, -30.0], [0.01, -0.02, 1.5], cov, reset_counter=k)
            assert rec.log_keyframe(t, k, _pose(k), None if k == 0 else _pose(k + 1), {"points": 3, "lines": 9},
                                    55.0, {"cnn": 40.5, "graph": 6.0})
    s = read_session(path)
    assert rec.stats().total_dropped == 0 and rec.stats().error is None
    assert s.ignored_topics == ()
    for topic in ls.ALL_TOPICS:
        assert s.message_counts[topic] == (4 if topic == ls.TOPIC_TF else 3), topic  # + the static enu->ned

    ims = s.images[ls.TOPIC_CAMERA_IMAGE]
    assert [r.time_usec for r in ims] == [T0, T0 + 500_000, T0 + 1_000_000]
    assert ims[1].data == jpeg_bytes and ims[1].format == "jpeg"  # JPEG input passes through untouched
    assert ims[0].format == "jpeg" and ims[0].frame_id == ls.FRAME_CAMERA
    assert np.abs(ims[0].decode_rgb().astype(int) - img).mean() < 3.0
    heat = s.images[ls.TOPIC_CNN_HEATMAPS][0]
    assert heat.format == "png"
    np.testing.assert_array_equal(heat.decode_rgb(), colourise_heatmaps(hm))
    np.testing.assert_array_equal(s.images[ls.TOPIC_CNN_PRIOR][2].decode_rgb(), colourise_heatmaps(hm * 0.5))

    cal = s.calibrations[0]
    hcal = [c for c in s.calibrations if c.topic == ls.TOPIC_CNN_CALIBRATION][0]
    assert (hcal.width_px, hcal.height_px) == (320, 240) and hcal.K[0, 0] == pytest.approx(457.0 / 2)
    assert (cal.width_px, cal.height_px, cal.distortion_model, cal.frame_id) == (640, 480, "plumb_bob", ls.FRAME_CAMERA)
    np.testing.assert_allclose(cal.K, K)
    assert cal.dist == (0.1, -0.05, 0.0, 0.0, 0.01)
    lines = s.log_lines
    assert [(x.level, x.name, x.message) for x in lines] == [("WARNING", "companion.test", f"warning {k}")
                                                             for k in range(3)]
    err = s.pose_errors[ls.TOPIC_ERROR_ESTIMATE][1]
    d_t = float(np.linalg.norm(_pose(2).t - _pose(1).t))
    assert err.translation_m == pytest.approx(d_t) and err.position_sigma_m == pytest.approx(0.5)
    assert err.position_nees == pytest.approx(d_t**2 / 0.25)
    assert err.rotation_deg == pytest.approx(np.degrees(rotation_angle_rad(_pose(1).R, _pose(2).R)))
    tel_err = s.pose_errors[ls.TOPIC_ERROR_TELEMETRY][0]
    assert tel_err.translation_m == 0.0 and math.isnan(tel_err.position_nees)
    hm_ann = s.annotations[ls.TOPIC_HEATMAP_ANNOTATIONS][0]  # heatmap overlays in heatmap pixels, unscaled
    np.testing.assert_allclose(hm_ann.predicted_uv_px, pred / 2, atol=1e-9)

    ann = s.annotations[ls.TOPIC_SEARCH_ANNOTATIONS][2]
    np.testing.assert_allclose(ann.predicted_uv_px, pred, atol=1e-9)
    np.testing.assert_allclose(ann.measured_uv_px, meas, atol=1e-9)
    assert len(ann.polylines_uv_px) == 1
    np.testing.assert_allclose(ann.polylines_uv_px[0], poly, atol=1e-9)

    for topic in POSE_TOPICS:
        times, poses = s.pose_track(topic)
        assert list(times) == [T0, T0 + 500_000, T0 + 1_000_000]
        assert all(p.is_close(_pose(k), 1e-9, 1e-9) for k, p in enumerate(poses))
        assert s.poses[topic][0].frame_id == ls.FRAME_NED
    assert s.poses[ls.TOPIC_POSE_GROUNDTRUTH][1].pose.is_close(_pose(11), 1e-9, 1e-9)

    static, *tf = s.transforms
    assert (static.parent_frame_id, static.child_frame_id, static.time_usec) == (ls.FRAME_ENU, ls.FRAME_NED, T0)
    np.testing.assert_allclose(static.T_parent_child.R, ls.R_ENU_NED, atol=1e-12)
    assert tf[2].child_frame_id == ls.FRAME_BODY and tf[2].T_parent_child.is_close(_pose(2), 1e-9, 1e-9)

    turb = s.scenes[ls.TOPIC_SCENE_TURBINE][0]
    np.testing.assert_allclose(turb.skeleton_points_m, skel)
    assert turb.skeleton_lines == LINES and turb.path_m is None and turb.frame_id == ls.FRAME_NED
    np.testing.assert_allclose(s.scenes[ls.TOPIC_SCENE_PATH][2].path_m, path_m)
    assert s.scenes[ls.TOPIC_SCENE_PATH][2].skeleton_points_m is None
    named = s.scenes[ls.TOPIC_SCENE_PATHS][0].named_paths_m
    assert set(named) == {"groundtruth", "published"}
    np.testing.assert_allclose(named["published"], path_m[:2])

    h = s.health[1]
    assert (h.time_usec, h.state, h.quality_percent, h.reason) == (T0 + 500_000, "TRACKING", 87.5, "3 points, 12 lines")
    d = s.diagnostics[0]
    assert d.name == "timing" and d.values == {"cnn_ms": 40.5, "queue": 2, "ok": True, "bad": None}
    e = s.estimates_sent[2]
    np.testing.assert_allclose(e.pos_ned_m, [1.0, 2.0, -30.0])
    np.testing.assert_allclose(e.rpy_rad, [0.01, -0.02, 1.5])
    np.testing.assert_array_equal(np.isnan(e.covariance), np.isnan(cov))
    np.testing.assert_allclose(e.covariance[~np.isnan(cov)], cov[~np.isnan(cov)])
    assert e.reset_counter == 2
    np.testing.assert_allclose(e.T_world_body.R, rotation_from_euler_rpy(0.01, -0.02, 1.5), atol=1e-12)
    k0, k1 = s.keyframes[0], s.keyframes[1]
    assert k0.T_world_body_optimised is None and k0.index == 0
    assert k1.T_world_body_optimised is not None and k1.T_world_body_optimised.is_close(_pose(2), 1e-9, 1e-9)
    assert k1.T_world_body_telemetry.is_close(_pose(1), 1e-9, 1e-9)
    assert k1.counts == {"points": 3, "lines": 9} and k1.latency_ms == 55.0
    assert k1.timings_ms == {"cnn": 40.5, "graph": 6.0}
    assert s.time_range_usec == (T0, T0 + 1_000_000)


def test_schemas_are_foxglove_and_decodable_by_generic_readers(tmp_path: Path) -> None:
    """What Foxglove sees: schema names, encodings, and self-describing protobuf descriptors."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    path = tmp_path / "s.mcap"
    with SessionRecorder(path) as rec:
        rec.log_image(ls.TOPIC_CAMERA_IMAGE, T0, _test_image())
        rec.log_heatmaps(ls.TOPIC_CNN_HEATMAPS, T0, _heatmaps())
        rec.log_annotations(ls.TOPIC_SEARCH_ANNOTATIONS, T0, [[1, 2]], [[2, 3]])
        rec.log_pose(ls.TOPIC_POSE_TELEMETRY, T0, _pose(0))
        rec.log_scene(ls.TOPIC_SCENE_TURBINE, T0, skeleton_points_m=np.zeros((6, 3)))
        rec.log_health(T0, "OK", 100, "")
        rec.log_keyframe(T0, 0, _pose(0), _pose(1))
    assert list_channels(path) == {
        ls.TOPIC_TF: "foxglove.FrameTransform",
        ls.TOPIC_CAMERA_IMAGE: "foxglove.CompressedImage",
        ls.TOPIC_CNN_HEATMAPS: "foxglove.CompressedImage",
        ls.TOPIC_SEARCH_ANNOTATIONS: "foxglove.ImageAnnotations",
        ls.TOPIC_POSE_TELEMETRY: "foxglove.PoseInFrame",
        ls.TOPIC_SCENE_TURBINE: "foxglove.SceneUpdate",
        ls.TOPIC_HEALTH: "turbine_loc.Health",
        ls.TOPIC_KEYFRAME: "turbine_loc.Keyframe",
    }
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes  # indexed: Foxglove can seek
        assert summary.statistics is not None and summary.statistics.message_count == 8
        seen = {}
        for schema, channel, _msg, decoded in reader.iter_decoded_messages(
            topics=[ls.TOPIC_CAMERA_IMAGE, ls.TOPIC_POSE_TELEMETRY, ls.TOPIC_TF]
        ):
            assert schema is not None and schema.encoding == "protobuf" and channel.message_encoding == "protobuf"
            seen[channel.topic] = decoded  # decoded from the descriptors in the file, not our classes
    assert seen[ls.TOPIC_CAMERA_IMAGE].format == "jpeg"
    assert seen[ls.TOPIC_POSE_TELEMETRY].pose.position.x == pytest.approx(10.0)
    assert seen[ls.TOPIC_TF].child_frame_id == "ned"
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    for ch in summary.channels.values():
        schema = summary.schemas[ch.schema_id]
        if schema.name.startswith("turbine_loc."):
            assert (schema.encoding, ch.message_encoding) == ("jsonschema", "json")
            assert json.loads(schema.data)["title"] == schema.name
    heat = next(c for c in summary.channels.values() if c.topic == ls.TOPIC_CNN_HEATMAPS)
    assert heat.metadata["turbine_loc.palette"].startswith("line_tower:#ff2828")


def test_metadata_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    with SessionRecorder(path, session={"vehicle": "sitl-1"}) as rec:
        rec.add_metadata("config", {"camera.hfov_deg": "70.0", "graph.isam2_relinearize_skip": "1"})
        rec.add_metadata("model", {"file": "skeleton.onnx", "sha256": "ab" * 32})
        rec.log_health(T0, "WAITING", 0, "no telemetry yet")
        with pytest.raises(ValidationError, match="must be str"):
            rec.add_metadata("bad", {"x": 1.0})  # type: ignore[dict-item]
    s = read_session(path)
    assert s.metadata["config"] == {"camera.hfov_deg": "70.0", "graph.isam2_relinearize_skip": "1"}
    assert s.metadata["model"]["sha256"] == "ab" * 32
    meta = s.metadata[ls.SESSION_METADATA_NAME]
    assert meta["format"] == ls.SESSION_FORMAT and meta["format_version"] == ls.FORMAT_VERSION
    assert meta["vehicle"] == "sitl-1"


def test_decimation_and_downscaling_keep_annotations_aligned(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    cfg = RecorderConfig(image_scale=0.5, image_decimation=3, heatmap_decimation=2)
    img = _test_image(120, 160)
    pred = np.array([[20.0, 30.0], [100.0, 90.0]])
    with SessionRecorder(path, cfg) as rec:
        queued = [rec.log_image(ls.TOPIC_CAMERA_IMAGE, T0 + k, img) for k in range(7)]
        for k in range(4):
            rec.log_heatmaps(ls.TOPIC_CNN_HEATMAPS, T0 + k, _heatmaps())
        rec.log_annotations(ls.TOPIC_SEARCH_ANNOTATIONS, T0, pred, pred + 1.0)
    assert queued == [True, False, False, True, False, False, True]
    st = rec.stats()
    assert st.decimated == {ls.TOPIC_CAMERA_IMAGE: 4, ls.TOPIC_CNN_HEATMAPS: 2}
    s = read_session(path)
    assert [r.time_usec for r in s.images[ls.TOPIC_CAMERA_IMAGE]] == [T0, T0 + 3, T0 + 6]
    assert s.images[ls.TOPIC_CAMERA_IMAGE][0].decode_rgb().shape == (60, 80, 3)
    assert len(s.images[ls.TOPIC_CNN_HEATMAPS]) == 2
    np.testing.assert_allclose(s.annotations[ls.TOPIC_SEARCH_ANNOTATIONS][0].predicted_uv_px, pred, atol=1e-9)
    # In the file the points are in the half-size image's corner-origin pixels, as Foxglove draws them.
    from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        (_, _, msg), = make_reader(fh).iter_messages(topics=[ls.TOPIC_SEARCH_ANNOTATIONS])
    first = ImageAnnotations.FromString(msg.data).points[0].points[0]
    assert (first.x, first.y) == ((20.0 + 0.5) * 0.5, (30.0 + 0.5) * 0.5)


def test_bad_arguments_are_refused_at_the_call(tmp_path: Path) -> None:
    with SessionRecorder(tmp_path / "s.mcap") as rec:
        with pytest.raises(ValidationError, match="heatmap stack"):
            rec.log_heatmaps(ls.TOPIC_CNN_HEATMAPS, T0, np.zeros((3, 4, 4), np.float32))
        with pytest.raises(ValidationError, match="pair up"):
            rec.log_annotations(ls.TOPIC_SEARCH_ANNOTATIONS, T0, [[1, 2]], [[1, 2], [3, 4]])
        with pytest.raises(ValidationError, match="non-negative integer"):
            rec.log_pose(ls.TOPIC_POSE_TELEMETRY, -1, _pose(0))
        with pytest.raises(ValidationError, match="uint8"):
            rec.log_image(ls.TOPIC_CAMERA_IMAGE, T0, np.zeros((4, 4, 3), np.float32))  # type: ignore[arg-type]
        with pytest.raises(ValidationError, match="neither JPEG nor PNG"):
            rec.log_image(ls.TOPIC_CAMERA_IMAGE, T0, b"GIF89a....")
        rec.log_pose(ls.TOPIC_POSE_TELEMETRY, T0, _pose(0))
        with pytest.raises(ValidationError, match="carries foxglove.PoseInFrame"):
            rec.log_heatmaps(ls.TOPIC_POSE_TELEMETRY, T0, _heatmaps())
    assert rec.log_pose(ls.TOPIC_POSE_TELEMETRY, T0 + 1, _pose(0)) is False  # after close: dropped, counted
    assert rec.stats().dropped == {ls.TOPIC_POSE_TELEMETRY: 1}
    assert read_session(tmp_path / "s.mcap").message_counts[ls.TOPIC_POSE_TELEMETRY] == 1


class StalledDisk:
    """A file-like object whose writes hang until ``release`` is set, then crawl (a dying SD card)."""

    def __init__(self, delay_s: float = 0.002) -> None:
        self.buf = io.BytesIO()
        self.release = threading.Event()
        self.delay_s = delay_s
        self.timed_out = False

    def write(self, b: bytes) -> int:
        if not self.release.is_set() and not self.release.wait(20.0):
            self.timed_out = True  # a recorder that blocks its caller would end up here
        time.sleep(self.delay_s)
        return self.buf.write(b)

    def tell(self) -> int:
        return self.buf.tell()

    def flush(self) -> None:
        pass


def test_stalled_disk_drops_and_counts_but_never_blocks_the_caller() -> None:
    disk = StalledDisk()
    cap = 20
    cfg = RecorderConfig(queue_max_messages=cap, fsync=False)
    rec = SessionRecorder(disk, cfg)  # type: ignore[arg-type]
    n = 60  # 2 s of 30 Hz estimates while the disk is stalled
    period = 1.0 / 30.0
    t_start = time.monotonic()
    lateness = []
    for k in range(n):
        due = t_start + k * period
        time.sleep(max(0.0, due - time.monotonic()))
        lateness.append(time.monotonic() - due)
        rec.log_pose(ls.TOPIC_POSE_PUBLISHED, T0 + int(k * period * 1e6), _pose(k))
    assert not disk.release.is_set()  # every call above returned while the disk was hung
    st = rec.stats()
    # The writer is stuck writing the file header; the queue holds the session metadata + cap-1 poses.
    assert st.dropped == {ls.TOPIC_POSE_PUBLISHED: n - (cap - 1)}
    assert st.queue_depth == cap and st.total_written == 0
    print(f"\n30 Hz producer on a stalled disk: max lateness {max(lateness) * 1e3:.1f} ms over {n} calls")
    disk.release.set()
    final = rec.close(timeout_s=20.0)
    assert not disk.timed_out and final.error is None
    assert final.written == {ls.TOPIC_TF: 1, ls.TOPIC_POSE_PUBLISHED: cap - 1}
    assert final.dropped == {ls.TOPIC_POSE_PUBLISHED: n - (cap - 1)}
    # What was kept is a valid session: the first cap-1 poses.
    path = _dump(disk.buf.getvalue())
    try:
        s = read_session(path)
        _times, poses = s.pose_track(ls.TOPIC_POSE_PUBLISHED)
        assert len(poses) == cap - 1 and poses[-1].is_close(_pose(cap - 2), 1e-9, 1e-9)
    finally:
        os.unlink(path)


def _dump(data: bytes) -> str:
    import tempfile

    fd, name = tempfile.mkstemp(suffix=".mcap")
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
    return name


def test_disk_error_stops_logging_without_raising(tmp_path: Path) -> None:
    class FullDisk(StalledDisk):
        def write(self, b: bytes) -> int:
            if self.buf.tell() > 2000:
                raise OSError(28, "No space left on device")
            return self.buf.write(b)

    rec = SessionRecorder(FullDisk(), RecorderConfig(fsync=False, flush_interval_s=0.01))  # type: ignore[arg-type]
    for k in range(300):
        rec.log_pose(ls.TOPIC_POSE_TELEMETRY, T0 + k * 33_333, _pose(k))
        if k % 50 == 0:
            time.sleep(0.05)
    st = rec.close()
    assert st.error is not None and "No space left on device" in st.error
    assert st.written.get(ls.TOPIC_POSE_TELEMETRY, 0) + st.dropped[ls.TOPIC_POSE_TELEMETRY] == 300
    assert st.dropped[ls.TOPIC_POSE_TELEMETRY] > 0


_CHILD = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from companion.core.frames import Pose
    from companion.io import log_schema as ls
    from companion.io.mcap_log import RecorderConfig, SessionRecorder

    rec = SessionRecorder(sys.argv[1], RecorderConfig())
    rec.add_metadata("config", {"rate_hz": "100"})
    img = np.zeros((48, 64, 3), np.uint8)
    t0 = time.monotonic()
    k = 0
    while True:
        due = t0 + k * 0.01
        time.sleep(max(0.0, due - time.monotonic()))
        t_usec = 1_000_000 + k * 10_000            # data time follows wall time: 100 Hz
        rec.log_pose(ls.TOPIC_POSE_TELEMETRY, t_usec, Pose(np.eye(3), [k * 0.1, 0.0, -30.0]))
        if k % 10 == 0:
            img[:] = k % 255
            rec.log_image(ls.TOPIC_CAMERA_IMAGE, t_usec, img)
            rec.log_health(t_usec, "TRACKING", 90.0, "")
        print(t_usec, flush=True)
        k += 1
    """
)


@pytest.mark.slow
def test_kill_9_loses_at_most_one_flush_interval(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    script = tmp_path / "child.py"
    script.write_text(_CHILD)
    proc = subprocess.Popen([sys.executable, str(script), str(path)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        first = None
        for line in proc.stdout:
            t = int(line)
            first = t if first is None else first
            if t - first >= 2_730_000:  # 2.73 s of data logged (not on a flush boundary)
                break
        os.kill(proc.pid, signal.SIGKILL)
        rest = proc.stdout.read().split()
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    last_logged = int(rest[-1]) if rest else t
    with pytest.raises(LogError, match="log-recover"):
        read_session(path)  # no footer: the reader says what to do
    res = recover(path, tmp_path / "fixed.mcap")
    assert not res.complete and res.chunks >= 3 and res.chunks_unreadable == 0 and res.orphan_messages == 0
    s = read_session(tmp_path / "fixed.mcap")
    times, poses = s.pose_track(ls.TOPIC_POSE_TELEMETRY)
    # Everything recovered is the exact prefix of what was logged: no gaps, no damage.
    np.testing.assert_array_equal(times, 1_000_000 + 10_000 * np.arange(len(times)))
    assert all(p.t[0] == pytest.approx(0.1 * k) for k, p in enumerate(poses))
    assert s.metadata["config"] == {"rate_hz": "100"}
    assert len(s.images[ls.TOPIC_CAMERA_IMAGE]) >= len(times) // 10 - 1
    loss_s = (last_logged - int(times[-1])) / 1e6
    print(f"\nkill -9: {len(times)} poses recovered, {loss_s:.3f} s of logged data lost, "
          f"{res.bytes_in - res.bytes_salvaged} torn bytes")
    assert 0.0 <= loss_s <= 1.0


def test_heatmap_colours_one_per_channel() -> None:
    st = np.zeros((N_CHANNELS, 2, N_CHANNELS), np.float32)
    for c in range(N_CHANNELS):
        st[c, :, c] = 1.0
    st[0, 1, 1] = 0.5  # overlap: the brighter contribution wins per colour component
    rgb = colourise_heatmaps(st)
    assert rgb.shape == (2, N_CHANNELS, 3) and rgb.dtype == np.uint8
    for c in range(N_CHANNELS):
        assert tuple(rgb[0, c]) == HEATMAP_PALETTE[c]
    assert tuple(rgb[1, 1]) == tuple(np.maximum(HEATMAP_PALETTE[1], np.round(np.array(HEATMAP_PALETTE[0]) * 0.5)))
    assert len(set(HEATMAP_PALETTE)) == N_CHANNELS


def test_max_rate_keeps_images_at_most_that_often_by_their_own_time(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    img = _test_image()
    cfg = RecorderConfig(image_max_rate_hz=2.0, heatmap_max_rate_hz=1.0)
    with SessionRecorder(path, cfg) as rec:
        kept = [rec.log_image(ls.TOPIC_CAMERA_IMAGE, T0 + k * 66_667, img) for k in range(30)]  # 15 fps, 2 s
        hm = [rec.log_heatmaps(ls.TOPIC_CNN_HEATMAPS, T0 + k * 66_667, _heatmaps()) for k in range(30)]
        for k in range(30):
            assert rec.log_pose(ls.TOPIC_POSE_TELEMETRY, T0 + k * 66_667, _pose(k))  # never rate-limited
    assert [k for k, ok in enumerate(kept) if ok] == [0, 8, 16, 24]  # >= 0.5 s apart (8 x 66.7 ms)
    assert [k for k, ok in enumerate(hm) if ok] == [0, 15]
    st = rec.stats()
    assert st.decimated[ls.TOPIC_CAMERA_IMAGE] == 26 and st.decimated[ls.TOPIC_CNN_HEATMAPS] == 28
    s = read_session(path)
    assert s.message_counts[ls.TOPIC_CAMERA_IMAGE] == 4 and s.message_counts[ls.TOPIC_POSE_TELEMETRY] == 30
    with pytest.raises(ValidationError, match="image_max_rate_hz"):
        RecorderConfig(image_max_rate_hz=-1.0)


def test_log_handler_puts_app_warnings_on_the_log_channel(tmp_path: Path) -> None:
    from companion.io.mcap_log import RecorderLogHandler

    path = tmp_path / "s.mcap"
    logger = logging.getLogger("companion.test_recorder_handler")
    logger.setLevel(logging.INFO)
    now = [T0]
    with SessionRecorder(path, session_clock_now_usec=T0) as rec:
        h = RecorderLogHandler(rec, lambda: now[0], logging.WARNING)
        logger.addHandler(h)
        try:
            logger.info("not at the handler's level")
            logger.warning("5 consecutive rejections")
            now[0] += 1_000_000
            logger.error("frame rejected: %s", "bad size")
        finally:
            logger.removeHandler(h)
        offset = rec.log_time_offset_usec
    s = read_session(path)
    assert [(x.time_usec, x.level, x.message) for x in s.log_lines] == [
        (T0, "WARNING", "5 consecutive rejections"), (T0 + 1_000_000, "ERROR", "frame rejected: bad size")]
    assert s.log_lines[0].name == "companion.test_recorder_handler"
    assert abs(offset + T0 - time.time() * 1e6) < 60e6  # wall clock = session clock + the session's offset
