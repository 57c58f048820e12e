"""sitl soak: the error model stays what the scenario specifies over a long soak, and the soak measures the app, not
the harness's flight record."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from sitl.scenario import load_scenario
from sitl.soak import _report, _Segments, format_soak, soak_scenario


def _max_position_error_m(scenario, until_s: float, n: int = 80) -> float:
    traj, errors = scenario.trajectory(), scenario.error_model()
    worst = 0.0
    for t in np.linspace(0.0, until_s, n):
        s = traj.state_at(int(t * 1e6))
        worst = max(worst, float(np.linalg.norm(errors.corrupt(s).pos_ned_m - s.pos_ned_m)))
    return worst


def test_a_soak_keeps_the_scenarios_telemetry_error_for_the_whole_hour() -> None:
    """The benign drift is an integrated random walk scaled to 2.5 m at the scenario's 90 s: flown forth and back
    for longer it reached ~10 m by 240 s, and an earlier soak lost tracking for good ~3.5 min in (the telemetry
    was 4x worse than the companion is configured to expect). The soak scales it to its own duration."""
    base = load_scenario("onshore_default")
    drift, noise = base.errors.position_drift_m, base.errors.gps_noise_m
    bound = drift + 4.0 * noise * np.sqrt(3.0)  # the drift's magnitude plus the white noise's 4 sigma (3 axes)
    soak = soak_scenario("onshore_default", 3600.0)
    assert soak.errors.drift_reach_s == 3600.0 and soak.trajectory().duration_usec == 3_600_000_000
    assert _max_position_error_m(soak, 3600.0) <= bound
    # what the unscaled model did over the same forth-and-back flight (why the soak scales it)
    unscaled = replace(soak, errors=base.errors)
    unscaled.__dict__["_trajectory"] = soak.trajectory()
    assert _max_position_error_m(unscaled, 300.0, 40) > 2.0 * bound


def test_a_soaks_heading_drift_never_exceeds_the_scenarios() -> None:
    """The drift is scaled to its magnitude *at* drift_reach_s; over an hour the default scenario's heading walk
    peaked at 12.7 deg (8.1 deg at 1,600 s) for 2.5 deg at 3,600 s, beyond the correction filter's 8 deg
    plausibility bound: every keyframe from 1,590 s on was refused and a 41 min soak went LOST at 1,626 s for good.
    The soak scales each drift so that its peak is the scenario's figure."""
    base = load_scenario("onshore_default")
    soak = soak_scenario("onshore_default", 3600.0)
    t = np.arange(0.0, 3600.0, 1.0) * 1e6
    err = soak.error_model().errors_at(t)
    assert np.degrees(np.max(np.abs(err.heading_drift_rad))) <= base.errors.heading_drift_deg + 1e-6
    assert np.max(np.linalg.norm(err.drift_ned_m, axis=1)) <= base.errors.position_drift_m + 1e-6
    unscaled = replace(soak.errors, heading_drift_deg=base.errors.heading_drift_deg)  # the earlier soak's
    peak = np.degrees(np.max(np.abs(replace(soak, errors=unscaled).error_model().errors_at(t).heading_drift_rad)))
    assert peak > 8.0  # what made the keyframes implausible


def test_the_soak_report_is_written_from_segments_and_samples(tmp_path: Path) -> None:
    truth = load_scenario("onshore_default").trajectory()
    segs = _Segments(truth, 4.0, 4, error_every=1)
    from sitl.offline import FlightRecord, PosedSample

    for k in range(120):  # 30 Hz over 4 s; estimates from 1 s on, 0.5 m north of the truth
        t = int(k * 1e6 / 30)
        p = truth.pose_at(t)
        est = None if t < 1_000_000 else PosedSample(t, type(p)(p.R, p.t + np.array([0.5, 0.0, 0.0])))
        segs(t, est)
    rec = FlightRecord(frames=60, keyframes=12, publish_ticks=120, estimates_sent=90,
                       keyframe_latency_ms=[10.0] * 6 + [12.0] * 6, keyframe_cpu_ms=[8.0] * 6 + [8.0] * 6,
                       health_events=["  1.00s A -> LOST: x"])
    samples: list[dict[str, float | None]] = [
        {"wall_s": float(i), "sim_s": i * 0.4, "rss_mb": 200.0 + i, "python_heap_mb": 50.0} for i in range(11)]
    r = _report({"scenario": "s", "simulated_s": 4.0, "perception": "oracle", "segments": 2,
                 "python_heap_traced": True}, samples, segs, rec, 10.0)
    json.dumps(r)  # soak.json is plain JSON
    assert r["complete"] and r["sent_fraction"] == 0.75 and len(r["lost_events"]) == 1
    assert [s["sent_fraction"] for s in r["segments_by_sim_time"]] == [0.0, 1.0, 1.0, 1.0]
    assert all(abs(s["translation_rmse_m"] - 0.5) < 1e-9 for s in r["segments_by_sim_time"][1:])
    assert abs(r["rss_mb"]["slope_second_half_mb_per_h"] - 3600.0) < 1e-6  # 1 MB per wall second
    assert abs(r["rss_mb"]["python_heap_slope_second_half_mb_per_sim_h"]) < 1e-6
    assert r["latency_p50_last_over_first"] == 1.2 and r["cpu_p50_last_over_first"] == 1.0
    assert "LOST 1x" in format_soak(r)
    partial = _report({"simulated_s": 4.0}, samples[:3], segs, None, None)
    assert not partial["complete"] and partial["rss_mb"]["last"] == 202.0


def test_a_soak_can_start_late_and_log_each_keyframe(tmp_path: Path) -> None:
    """``sitl soak --start S --keyframe-log-from S``: a fresh app meets the soak's flight under way at S (the
    telemetry streaming 10 s before it), so a time of a long soak is looked at without flying up to it, and every
    keyframe from then on says why it was good or not (issue 20: a LOST at 1,626 s of a 41 min soak)."""
    from sitl.soak import _KeyframeLog, run_soak

    r = run_soak("onshore_default", 32.0, "oracle", tmp_path, sample_s=60.0, segments=1, start_s=30.0,
                 keyframe_log_from_s=31.0)
    fps = load_scenario("onshore_default").camera.fps
    assert r["start_s"] == 30.0 and r["frames"] == round(2 * fps) + 1  # 30.0 .. 32.0 s, not 0 .. 32 s
    assert r["keyframes"] >= 1 and r["estimates"] >= 1  # the fresh app locked on mid-flight
    rows = [line.split("\t") for line in (tmp_path / "keyframes.tsv").read_text().splitlines()]
    assert tuple(rows[0]) == _KeyframeLog.COLUMNS and len(rows) >= 2
    t = [float(row[0]) for row in rows[1:]]
    assert min(t) >= 31.0 and all(row[9] in ("TRACKING", "DEGRADED", "WAITING_FOR_TURBINE", "LOST") for row in rows[1:])
    assert all(float(row[11]) < 1.0 for row in rows[1:] if row[7] == "accepted")  # oracle keyframes near the truth
