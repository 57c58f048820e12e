"""A real ``sitl fly --offline`` session (shipped CNN, short CI scenario): it opens against the shipped Foxglove
layout (every topic the layout names is there with messages, the fields its plots read exist), its transform tree
places the camera at every image, log times are wall-clock and monotonic per channel, and ``companion export`` ->
evo and ``companion report`` reproduce the run's report.json."""

from __future__ import annotations

import json
import math
import re
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.io import log_schema as ls
from companion.io.mcap_read import read_session
from companion.io.tum import export_tum
from companion.reporting import write_report
from sitl.fly import FlyOptions, fly

SCENARIO = Path(__file__).resolve().parents[1] / "fixtures" / "scenario_ci.toml"


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    out = tmp_path_factory.mktemp("fly")
    # 20 s: the first estimate is sent at 17.8 s, once the images fix the pose better than a GNSS fix (the
    # tower climb's first views leave the height free; engineer F's estimator, surgical edit)
    report = fly(FlyOptions(scenario=str(SCENARIO), out_dir=out, offline=True, duration_s=20.0))
    assert report["session_log"] == str(out / "session.mcap")
    # FlyOptions.plot (the default) draws the flight plot; the other fly tests skip it, this one checks it
    assert (out / "flight.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    return out, report


def _raw_messages(path: Path) -> list[tuple[str, str, int, int, bytes]]:
    """(topic, schema, log_time ns, publish_time ns, data) in file order."""
    from mcap.reader import make_reader

    with path.open("rb") as fh:
        return [(c.topic, s.name if s else "", m.log_time, m.publish_time, m.data)
                for s, c, m in make_reader(fh).iter_messages(log_time_order=False)]


def _layout_topics(layout: dict[str, Any]) -> tuple[set[str], list[str]]:
    """(topics the layout names, message paths its Plot / StateTransitions panels read)."""
    topics: set[str] = set()
    paths: list[str] = []
    for panel_id, cfg in layout["configById"].items():
        kind = panel_id.split("!")[0]
        if kind == "3D":
            topics |= {t for t, v in cfg["topics"].items() if v.get("visible")}
            topics |= {v["cameraInfoTopic"] for v in cfg["topics"].values() if "cameraInfoTopic" in v}
        elif kind == "Image":
            im = cfg["imageMode"]
            topics |= {im["imageTopic"], im["calibrationTopic"], *im["annotations"]}
        elif kind in ("Plot", "StateTransitions"):
            paths += [p["value"] for p in cfg["paths"]]
        elif kind == "RosOut":
            topics.add(cfg["topicToRender"])
        else:
            raise AssertionError(f"unexpected panel {panel_id}")
    topics |= {p.split(".")[0] for p in paths}
    return topics, paths


def test_every_topic_and_field_of_the_shipped_layout_is_in_the_session(flight: tuple[Path, dict[str, Any]]):
    out, _ = flight
    layout = json.loads(ls.FOXGLOVE_LAYOUT.read_text())
    topics, paths = _layout_topics(layout)
    assert {"/camera/image", "/cnn/heatmaps", "/error/estimate", "/health", "/log", "/scene/turbine"} <= topics
    msgs = _raw_messages(out / "session.mcap")
    count: dict[str, int] = defaultdict(int)
    first_json: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for topic, schema, _, _, data in msgs:
        count[topic] += 1
        if schema.startswith("turbine_loc."):
            first_json[topic].append(json.loads(data))
    missing = sorted(t for t in topics if count[t] == 0)
    assert not missing, f"layout topics without messages: {missing}"
    for p in paths:  # every plotted field resolves (to a number or a state) in some message of its topic
        topic, field = p.split(".", 1)
        m = re.fullmatch(r"(\w+)(?:\[(\d+)\])?", field)
        assert m, p
        values = [d[m.group(1)] if m.group(2) is None else d[m.group(1)][int(m.group(2))] for d in first_json[topic]]
        assert any(v is not None for v in values), p
    s = read_session(out / "session.mcap")
    assert s.ignored_topics == ()
    assert s.log_lines[0].message.startswith("session log started")
    assert {h.state for h in s.health} >= {"TRACKING"}
    last = s.scenes[ls.TOPIC_SCENE_PATHS][-1].named_paths_m
    assert set(last) == {"groundtruth", "telemetry", "published"}
    assert len(last["groundtruth"]) == 101  # 0 to 20 s at 5 Hz, the last sent at 20 s


def test_transform_tree_resolves_camera_to_ned_at_every_image_time(flight: tuple[Path, dict[str, Any]]):
    out, _ = flight
    s = read_session(out / "session.mcap")
    tf: dict[tuple[str, str], dict[int, Any]] = defaultdict(dict)
    for r in s.transforms:
        tf[(r.parent_frame_id, r.child_frame_id)][r.time_usec] = r.T_parent_child
    cal = {c.time_usec: c for c in s.calibrations if c.topic == ls.TOPIC_CAMERA_CALIBRATION}
    tel = dict(zip(*s.pose_track(ls.TOPIC_POSE_TELEMETRY_FRAME), strict=True))
    images = s.images[ls.TOPIC_CAMERA_IMAGE]
    assert len(images) > 50
    T_body_cam = None
    for im in images:
        t = im.time_usec
        assert im.frame_id == ls.FRAME_CAMERA
        T_nb = tf[(ls.FRAME_NED, ls.FRAME_BODY)][t]  # exactly at the image's time: no interpolation needed
        T_bc = tf[(ls.FRAME_BODY, ls.FRAME_CAMERA)][t]
        assert (ls.FRAME_ENU, ls.FRAME_NED) in tf and t in tf[(ls.FRAME_ENU, ls.FRAME_NED)]
        assert T_nb.is_close(tel[t], 1e-9, 1e-9)  # the pose the pipeline took for this frame
        T_body_cam = T_body_cam or T_bc
        assert T_bc.is_close(T_body_cam, 1e-12, 1e-12)
        h, w = im.decode_rgb().shape[:2]  # the calibration of this very image (its size, at this time)
        assert (cal[t].width_px, cal[t].height_px, cal[t].frame_id) == (w, h, ls.FRAME_CAMERA)
    # the camera looks along body x (forward) with OpenCV axes: camera z is body x
    assert T_body_cam is not None
    np.testing.assert_allclose(T_body_cam.R[:, 2], [1.0, 0.0, 0.0], atol=0.35)
    hm = s.images[ls.TOPIC_CNN_HEATMAPS][0].decode_rgb()
    hcal = [c for c in s.calibrations if c.topic == ls.TOPIC_CNN_CALIBRATION]
    assert hcal and (hcal[0].width_px, hcal[0].height_px) == (hm.shape[1], hm.shape[0])


def test_log_times_are_wall_clock_and_monotonic_per_channel(flight: tuple[Path, dict[str, Any]]):
    out, _ = flight
    meta = read_session(out / "session.mcap").metadata[ls.SESSION_METADATA_NAME]
    offset_ns = int(meta[ls.META_LOG_TIME_OFFSET_USEC]) * 1000
    last: dict[str, int] = {}
    for topic, _, log_ns, pub_ns, _ in _raw_messages(out / "session.mcap"):
        assert log_ns == pub_ns + offset_ns  # publish_time keeps the session clock (flight time)
        assert log_ns >= last.get(topic, 0), topic
        last[topic] = log_ns
    assert min(last.values()) > 1_600_000_000 * 10**9  # wall clock (2020 on), not 1970


def _evo_ape(gt: Path, est: Path) -> tuple[float, float, int]:
    from evo.core import metrics, sync
    from evo.tools import file_interface

    ref, traj = file_interface.read_tum_trajectory_file(str(gt)), file_interface.read_tum_trajectory_file(str(est))
    ref, traj = sync.associate_trajectories(ref, traj)  # evo_ape's default association (10 ms)
    out = []
    for rel in (metrics.PoseRelation.translation_part, metrics.PoseRelation.rotation_angle_deg):
        ape = metrics.APE(rel)
        ape.process_data((ref, traj))
        out.append(float(ape.get_statistic(metrics.StatisticsType.rmse)))
    return out[0], out[1], traj.num_poses


@pytest.mark.slow
def test_export_then_evo_ape_reproduces_report_json(flight: tuple[Path, dict[str, Any]], tmp_path: Path):
    out, report = flight
    res = export_tum(out / "session.mcap", tmp_path)
    assert res.time_origin_usec == 0 and set(res.evo_commands) == {"telemetry", "telemetry_smoothed", "estimate"}
    for name, (key, n_key) in {"telemetry": ("telemetry", "telemetry_poses"),
                               "estimate": ("estimate", "estimate_poses")}.items():
        t, r, n = _evo_ape(res.files[f"groundtruth_at_{name}"], res.files[name])
        assert n == report[n_key]
        assert t == pytest.approx(report["ape_translation_rmse_m"][key], rel=0.01)
        assert r == pytest.approx(report["ape_rotation_rmse_deg"][key], rel=0.01)
    t, r, n = _evo_ape(res.files["groundtruth_at_telemetry_smoothed"], res.files["telemetry_smoothed"])
    sm = report["telemetry_smoothed"]
    assert n == sm["poses"] and t == pytest.approx(sm["ape_translation_rmse_m"], rel=0.01)
    assert sm["ape_translation_rmse_m"] != pytest.approx(report["ape_translation_rmse_m"]["telemetry"], rel=0.01)
    # the export is in the run's own time base: its estimate file is sitl fly's, pose for pose
    assert res.files["estimate"].read_text().splitlines()[1:] == (out / "estimate.tum").read_text().splitlines()[1:]
    # and sitl fly's own files give the same numbers with evo (ground truth at the estimate times too)
    for name in ("telemetry", "estimate"):
        t, r, _ = _evo_ape(out / f"groundtruth_at_{name}.tum", out / f"{name}.tum")
        assert t == pytest.approx(report["ape_translation_rmse_m"][name], rel=0.01)
        assert r == pytest.approx(report["ape_rotation_rmse_deg"][name], rel=0.01)


@pytest.mark.slow
def test_companion_report_agrees_with_report_json(flight: tuple[Path, dict[str, Any]], tmp_path: Path):
    out, report = flight
    err = write_report(out / "session.mcap", tmp_path).summary["error_vs_groundtruth"]
    assert err["definitions"]["telemetry_source"] == ls.TOPIC_POSE_TELEMETRY_RAW
    pairs = {"telemetry": (report["ape_translation_rmse_m"]["telemetry"], report["ape_rotation_rmse_deg"]["telemetry"]),
             "published": (report["ape_translation_rmse_m"]["estimate"], report["ape_rotation_rmse_deg"]["estimate"]),
             "telemetry_smoothed": (report["telemetry_smoothed"]["ape_translation_rmse_m"],
                                    report["telemetry_smoothed"]["ape_rotation_rmse_deg"])}
    for name, (t, r) in pairs.items():
        assert err[name]["position_rmse_m"] == pytest.approx(t, rel=1e-4), name
        assert err[name]["rotation_rmse_deg"] == pytest.approx(r, rel=1e-4), name
    assert err["published"]["n"] == report["estimate_poses"] and not math.isnan(err["published"]["position_max_m"])


def test_live_truth_file_shares_the_sessions_time_axis(tmp_path: Path):
    from companion.core.frames import Pose
    from companion.io.mcap_log import SessionRecorder
    from sitl.offline import FlightRecord, PosedSample
    from sitl.scenario import load_scenario
    from sitl.session_record import write_truth_session

    flight = load_scenario(SCENARIO).trajectory()
    start = 5_000_000_000  # the flight's start on the companion's host-monotonic clock
    session = tmp_path / "session.mcap"
    with SessionRecorder(session, session_clock_now_usec=start) as rec:
        rec.log_pose(ls.TOPIC_POSE_TELEMETRY, start, Pose())
    rec_f = FlightRecord()
    for k in range(60):
        t = k * 33_333
        T = flight.pose_at(t)
        rec_f.groundtruth.append(PosedSample(t, T))
        rec_f.telemetry.append(PosedSample(t, Pose(T.R, T.t + [1.0, 0.0, 0.0])))
        rec_f.estimates.append(PosedSample(t + 2_000, Pose(T.R, T.t), np.diag([0.04] * 3 + [1e-4] * 3)))
    assert write_truth_session(tmp_path / "truth.mcap", session, start, rec_f, flight) is not None
    a, b = read_session(session), read_session(tmp_path / "truth.mcap")
    off = {int(s.metadata[ls.SESSION_METADATA_NAME][ls.META_LOG_TIME_OFFSET_USEC]) for s in (a, b)}
    assert len(off) == 1  # one wall-clock axis for both files
    tel = b.pose_errors[ls.TOPIC_ERROR_TELEMETRY]
    assert len(tel) == 60 and tel[0].time_usec == start and all(e.translation_m == pytest.approx(1.0) for e in tel)
    est = b.pose_errors[ls.TOPIC_ERROR_ESTIMATE]
    assert est[1].time_usec == start + 35_333
    # the estimate is the truth 2 ms earlier: its error is the 2 ms of motion, and its NEES uses the 0.2 m sigma
    assert all(e.translation_m < 0.05 and e.position_sigma_m == pytest.approx(0.2) for e in est)
    assert est[5].position_nees == pytest.approx(est[5].translation_m**2 / 0.04)
    assert write_truth_session(tmp_path / "t2.mcap", tmp_path / "missing.mcap", start, rec_f, flight) is None


def test_live_export_of_session_and_truth_reproduces_the_scoring(tmp_path: Path):
    """The live report scores each estimate at its arrival time against the exact ground truth; `companion export
    session.mcap truth.mcap` -> evo gives the same numbers (ground truth interpolated from 30 Hz)."""
    from companion.core.frames import Pose, so3_exp
    from companion.io.mcap_log import SessionRecorder
    from sitl.offline import FlightRecord, PosedSample
    from sitl.scenario import load_scenario
    from sitl.scoring import score  # the report's own scoring
    from sitl.session_record import write_truth_session

    flight = load_scenario(SCENARIO).trajectory()
    start = 7_000_000_000
    session = tmp_path / "session.mcap"
    rec_f = FlightRecord()
    rng = np.random.default_rng(3)
    with SessionRecorder(session, session_clock_now_usec=start) as rec:
        for k in range(150):
            t = k * 33_333
            T = flight.pose_at(t)
            rec_f.groundtruth.append(PosedSample(t, T))
            rec_f.telemetry.append(PosedSample(t, Pose(T.R @ so3_exp([0, 0, 0.01]), T.t + [1.0, -0.5, 0.2])))
            ta = t + int(rng.integers(1_000, 30_000))  # arrival: up to 30 ms after the tick
            Ta = flight.pose_at(ta)
            rec_f.estimates.append(PosedSample(ta, Pose(Ta.R @ so3_exp([0.003, 0, 0]), Ta.t + rng.normal(0, 0.2, 3)),
                                               np.diag([0.04] * 3 + [1e-4] * 3)))
            rec.log_pose(ls.TOPIC_POSE_PUBLISHED, start + t, Ta)  # what the companion sent (its own stamp)
    write_truth_session(tmp_path / "truth.mcap", session, start, rec_f, flight)
    from companion.io.tum import make_trajectory

    tel = make_trajectory("telemetry", [s.t_usec for s in rec_f.telemetry], [s.T_world_body for s in rec_f.telemetry])
    est = make_trajectory("estimate", [s.t_usec for s in rec_f.estimates], [s.T_world_body for s in rec_f.estimates])
    sc = score(flight, tel, est)
    res = export_tum([session, tmp_path / "truth.mcap"], tmp_path / "tum")
    assert res.time_origin_usec == start  # from truth.mcap: the flight's start, report.json's time base
    for name in ("telemetry", "estimate"):
        t, r, n = _evo_ape(res.files[f"groundtruth_at_{name}"], res.files[name])
        assert n == 150
        assert t == pytest.approx(getattr(sc.ape_translation_rmse_m, name), rel=0.01)
        assert r == pytest.approx(getattr(sc.ape_rotation_rmse_deg, name), rel=0.01)
    # companion report of the same two files: the same numbers under the same names
    from companion.reporting import load_run, summarise

    err = summarise(load_run(session, [tmp_path / "truth.mcap"]))["error_vs_groundtruth"]
    assert err["definitions"]["published_source"] == ls.TOPIC_POSE_RECEIVED
    for key, name in (("telemetry", "telemetry"), ("published", "estimate")):
        assert err[key]["position_rmse_m"] == pytest.approx(getattr(sc.ape_translation_rmse_m, name), rel=1e-4)
        assert err[key]["rotation_rmse_deg"] == pytest.approx(getattr(sc.ape_rotation_rmse_deg, name), rel=1e-4)
