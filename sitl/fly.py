"""``sitl fly``: a simulated inspection flight with the real companion app, scored against ground truth.

Live (default): the mock PX4 (pymavlink, real MAVLink 2 on loopback UDP) and the simulated camera (TCP frame
stream) run here; ``companion run --config`` runs as a separate process, exactly as on a drone, talking
MAVLink through MAVSDK. The camera's frames are rendered first (worker processes; the trajectory is known),
so that during the flight the renderer neither takes the companion's CPU nor delays the frames: a real camera
forms its images in its own hardware. The flight starts once the companion is connected and flies in real time.
Offline (``--offline``): the same pipeline in-process on simulated time (:mod:`sitl.offline`).

Writes ``OUT/report.json`` (APE of telemetry and estimate, vision messages, publish rate, keyframes, keyframe
latency), ``groundtruth.tum``, ``telemetry.tum``, ``estimate.tum``, ``flight.png`` and, live, the session MCAP
log, the generated companion config and the companion's output.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.core.frames import Pose
from companion.errors import LinkError, TurbineLocError
from companion.io.frame_source import monotonic_usec
from companion.io.tum import make_trajectory, write_tum
from companion.perception import SHIPPED_MODEL
from companion.reporting import BASELINE_DEFINITIONS
from sitl.companion_config import parse_companion_set, write_companion_config
from sitl.gps_imu_error import RECEIVER_FIX_TYPE
from sitl.offline import FlightRecord, PosedSample, run_offline
from sitl.scenario import Scenario, load_scenario
from sitl.scoring import ape_series, check_goals, covariance_consistency, plot_flight, score
from sitl.session_record import write_truth_session

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FlyOptions:
    """``perception``: cnn (shipped model, default) or oracle (ground-truth heatmaps, for debugging only)."""

    scenario: str = "onshore_default"
    out_dir: Path = Path("runs/fly")
    offline: bool = False
    perception: str = "cnn"
    model: Path = SHIPPED_MODEL
    duration_s: float | None = None
    record: bool = True
    startup_timeout_s: float = 90.0
    #: the autopilot fuses the received estimates (sitl.ekf_fusion), closing the loop: deploy/PX4.md's profile
    #: "B" (GNSS-anchored) or "C" (no GNSS lon/lat), or "A" (monitor: the loop's machinery, nothing fused); True
    #: means "B"; None/False: open loop. Live: the mock does;
    #: offline: :mod:`sitl.closed_loop`
    fusion: str | bool | None = None
    #: live only: render the camera's frames before the flight (see :mod:`sitl.sim_camera`), at most the first
    #: ``prerender_max_s`` seconds of them (~55 kB a frame at 640x480: 250 MB at 15 fps); later frames, or all
    #: with False, are rendered during the flight
    prerender_camera: bool = True
    prerender_max_s: float = 300.0
    #: replace the scenario's seed (GPS/IMU error realisation, scenery); None: the scenario's own
    seed: int | None = None
    #: replace the scenario's ``[errors] profile`` (sitl.gps_imu_error.PROFILES); None: the scenario's own
    errors: str | None = None
    #: live only: the mock autopilot's clock runs at this rate x the wall clock (a lockstep simulator's
    #: real-time factor; see ``MockAutopilotConfig.clock_rate``)
    clock_rate: float = 1.0
    #: live only: a fault file (sitl.faults): a fault-injecting MAVLink relay and camera filter, and the table
    #: of what was sent during each fault (``report["faults"]``, ``OUT/faults.json``)
    faults: Path | None = None
    #: companion config overrides, ``SECTION.KEY=VALUE`` each (``sitl.companion_config.parse_companion_set``),
    #: written into the generated companion config on top of what ``sitl`` sets (an A/B of an estimator setting)
    companion_set: tuple[str, ...] = ()
    #: progress bars on a terminal (the offline flight's frames, the live pre-render; `sitl fly --no-progress`)
    show_progress: bool = False
    #: draw ``flight.png`` (matplotlib: about 1-2 s a flight, several at load; tests that read no plot skip it)
    plot: bool = True


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _sending_intervals_usec(arrivals_usec: list[int], gap_usec: int) -> np.ndarray:
    """The inter-arrival intervals (us) shorter than ``gap_usec``: the time covered while sending."""
    d = np.diff(np.sort(np.asarray(arrivals_usec, dtype=np.int64)))
    return d[d < gap_usec]


def publish_rate_hz(arrivals_usec: list[int], gap_usec: int = 500_000) -> float | None:
    """Messages per second while sending: time covered by inter-arrival intervals shorter than ``gap_usec``."""
    if len(arrivals_usec) < 2:
        return None
    d = _sending_intervals_usec(arrivals_usec, gap_usec)
    span = float(d.sum()) / 1e6
    return None if span <= 0 else float(len(d)) / span


def sending_fraction(arrivals_usec: list[int], start_usec: int, end_usec: int, gap_usec: int = 500_000) -> float:
    """Fraction of the flight ``[start_usec, end_usec]`` during which estimates arrived: time covered by
    inter-arrival intervals shorter than ``gap_usec`` (the time health allowed sending), 0..1."""
    span = end_usec - start_usec
    if span <= 0 or len(arrivals_usec) < 2:
        return 0.0
    return float(min(1.0, _sending_intervals_usec(arrivals_usec, gap_usec).sum() / span))


def _percentiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p99": None}
    return {"p50": float(np.percentile(values, 50)), "p99": float(np.percentile(values, 99))}


def _span(samples: list[PosedSample]) -> tuple[int, int]:
    return (samples[0].t_usec, samples[-1].t_usec) if samples else (0, 0)


def write_outputs(
    scenario: Scenario, rec: FlightRecord, out_dir: Path, configured_rate_hz: float, extra: dict[str, Any],
    plot: bool = True,
) -> dict[str, Any]:
    """Score, write report.json + TUM files + plot (``plot``), and return the report."""

    def traj(name: str, samples: list[PosedSample]):  # type: ignore[no-untyped-def]
        return make_trajectory(name, [s.t_usec for s in samples], [s.T_world_body for s in samples])

    gt, tel, est = (
        traj("groundtruth", rec.groundtruth),
        traj("telemetry", rec.telemetry),
        traj("estimate", rec.estimates),
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    flight = scenario.scoring_trajectory()  # the truth relative to the surveyed turbine (sitl.scenario)
    # the ground truth at each estimate's own time too: evo_ape pairs by nearest stamp, scoring by the same time
    gt_est = make_trajectory("groundtruth_at_estimate", est.times_usec,
                             [flight.pose_at(int(t)) for t in est.times_usec])
    gt_tel = make_trajectory("groundtruth_at_telemetry", tel.times_usec,
                             [flight.pose_at(int(t)) for t in tel.times_usec])
    smoothed = traj("telemetry_smoothed", rec.telemetry_smoothed)
    for t in (gt, tel, est, gt_est, gt_tel, *((smoothed,) if smoothed.poses else ())):
        write_tum(out_dir / f"{t.name}.tum", t)
    sc = score(flight, tel, est)
    sm_t, sm_r = ape_series(flight, smoothed).rmse()
    rate = publish_rate_hz([s.t_usec for s in rec.estimates])
    lat = _percentiles(rec.keyframe_latency_ms)
    goals = check_goals(scenario.goals, sc, rate, configured_rate_hz, lat["p99"])
    consistency = covariance_consistency(
        flight,
        [s.t_usec for s in rec.estimates],
        [s.T_world_body for s in rec.estimates],
        [s.covariance_6x6 for s in rec.estimates],
    )
    gaps = [(g.start_s, g.end_s) for g in scenario.view_gaps]
    if plot:
        plot_flight(out_dir / "flight.png", flight, tel, est, title=f"{scenario.name}", gaps_s=gaps)
    report: dict[str, Any] = {
        "scenario": scenario.name,
        "seed": scenario.seed,
        **sc.to_report(),
        "telemetry_smoothed": {"ape_translation_rmse_m": sm_t, "ape_rotation_rmse_deg": sm_r,
                               "poses": len(smoothed.poses)},
        "baseline_definitions": dict(BASELINE_DEFINITIONS),
        "evo_ape": {"telemetry": f"evo_ape tum {out_dir / 'groundtruth_at_telemetry.tum'} {out_dir / 'telemetry.tum'}",
                    "estimate": f"evo_ape tum {out_dir / 'groundtruth_at_estimate.tum'} {out_dir / 'estimate.tum'}"},
        "vision_messages_received": len(rec.estimates),
        "publish_rate_hz": rate,
        "sending_fraction": sending_fraction([s.t_usec for s in rec.estimates], *_span(rec.telemetry)),
        "configured_rate_hz": configured_rate_hz,
        "keyframes": rec.keyframes,
        "frames": rec.frames,
        "keyframe_latency_ms": lat,
        "covariance_consistency": consistency,
        "reset_counter_max": max(rec.reset_counters) if rec.reset_counters else 0,
        "health_events": rec.health_events,
        "goals": [{"name": g.name, "value": g.value, "limit": g.limit, "ok": g.passed} for g in goals],
        "goals_met": all(g.passed for g in goals),
        "wall_s": rec.wall_s,
        **extra,
    }
    (out_dir / "report.json").write_text(json.dumps(report, indent=2))
    return report


def format_table(report: dict[str, Any]) -> str:
    def f(v: Any, spec: str = ".3f") -> str:
        return "n/a" if v is None else format(v, spec)

    t, r = report["ape_translation_rmse_m"], report["ape_rotation_rmse_deg"]
    lines = [
        f"scenario {report['scenario']} ({report.get('mode', '')}, perception {report.get('perception', '')})",
        f"{'':28s}{'telemetry':>12s}{'estimate':>12s}",
        f"{'APE translation RMSE [m]':28s}{f(t['telemetry']):>12s}{f(t['estimate']):>12s}",
        f"{'APE rotation RMSE [deg]':28s}{f(r['telemetry']):>12s}{f(r['estimate']):>12s}",
        *([f"telemetry smoothed by the companion (no images): {f(ts['ape_translation_rmse_m'])} m, "
           f"{f(ts['ape_rotation_rmse_deg'])} deg"] if (ts := report.get("telemetry_smoothed") or {}).get("poses")
          else []),
        f"vision messages received {report['vision_messages_received']}, publish rate "
        f"{f(report['publish_rate_hz'], '.1f')} Hz (configured {report['configured_rate_hz']:.0f}), "
        f"keyframes {report['keyframes']}, keyframe latency p50/p99 "
        f"{f(report['keyframe_latency_ms']['p50'], '.0f')}/{f(report['keyframe_latency_ms']['p99'], '.0f')} ms",
    ]
    if report.get("sending_fraction") is not None:
        lines.append(
            f"estimates sent during {report['sending_fraction']:.0%} of the flight (health stops them when lost)"
        )
    cc = report.get("covariance_consistency") or {}
    if cc.get("n"):
        lines.append(
            f"covariance sent: position sigma {f(cc['position_sigma_median_m'], '.2f')} m, NEES "
            f"{f(cc['position_nees_mean'], '.1f')} (3 if honest), {f(cc['position_beyond_95'], '.0%')} beyond "
            f"its 95 % bound; yaw NEES {f(cc['yaw_nees_mean'], '.1f')} (1 if honest)"
        )
    ap = report.get("autopilot_fused")
    if ap:
        lines.append(
            f"closed loop (profile {report.get('fusion')}): the autopilot's fused pose "
            f"{f(ap['ape_translation_rmse_m'])} m / {f(ap['ape_rotation_rmse_deg'])} deg (GPS/IMU without fusion: "
            f"{f(t['telemetry'])} m / {f(r['telemetry'])} deg), horizontal error at most "
            f"{f(ap['horizontal_max_after_10s_m'], '.2f')} m after 10 s; estimates beyond 3 sigma: "
            f"{cc.get('beyond_3sigma')}"
        )
    for g in report["goals"]:
        lines.append(f"  goal {g['name']:30s} {f(g['value'])} vs {g['limit']}: {'ok' if g['ok'] else 'MISSED'}")
    return "\n".join(lines)


# ---- offline --------------------------------------------------------------------------------------
def fly_offline(scenario: Scenario, opts: FlyOptions) -> dict[str, Any]:
    from companion.io.config import load_config

    cfg_path = write_companion_config(
        opts.out_dir / "companion.toml",
        scenario,
        mavlink_url="udpin://127.0.0.1:14540",
        camera_url="tcp://127.0.0.1:5600",
        perception_mode=opts.perception,
        model=opts.model.resolve(),
        log_path=None,
        extra=parse_companion_set(opts.companion_set),
    )
    config = load_config(cfg_path)
    session = opts.out_dir / "session.mcap" if opts.record else None
    profile = fusion_profile(opts.fusion)
    closed: dict[str, Any] = {}
    if profile is not None:
        from sitl.closed_loop import run_closed_loop

        rec, loop = run_closed_loop(scenario, config, profile, opts.duration_s, opts.show_progress)
        session = None
        closed = closed_loop_report(scenario, profile, loop.autopilot, loop.fusion_stats,
                                    loop.position_resets, loop.yaw_resets)
    else:
        rec, _ = run_offline(scenario, config, opts.duration_s, session_path=session,
                             show_progress=opts.show_progress)
    return write_outputs(
        scenario,
        rec,
        opts.out_dir,
        config.output.rate_hz,
        {"mode": "offline", "perception": opts.perception, **rec.refused_good_corrections(),
         "session_log": None if session is None else str(session), **closed},
        opts.plot,
    )


def fusion_profile(fusion: str | bool | None) -> str | None:
    """``FlyOptions.fusion`` as a profile name (``"B"``, ``"C"``) or None (open loop)."""
    if fusion is None or fusion is False:
        return None
    p = "B" if fusion is True else str(fusion).upper()
    if p not in ("A", "B", "C"):
        raise TurbineLocError(f"--fusion must be A, B or C (deploy/PX4.md's profiles), got {fusion!r}")
    return p


def closed_loop_report(scenario: Scenario, profile: str, autopilot: list[PosedSample], fusion_stats: dict[str, Any],
                       position_resets: int, yaw_resets: int) -> dict[str, Any]:
    """The autopilot's side of a closed-loop flight for ``report.json``: its fused pose against the truth."""
    from sitl.scoring import autopilot_accuracy

    traj = make_trajectory("autopilot", [s.t_usec for s in autopilot], [s.T_world_body for s in autopilot])
    return {"fusion": profile, "autopilot_fused": {**autopilot_accuracy(scenario.trajectory(), traj),
                                                   "position_resets": position_resets, "yaw_resets": yaw_resets,
                                                   "fusion_stats": fusion_stats}}


# ---- live -----------------------------------------------------------------------------------------
def fly_live(scenario: Scenario, opts: FlyOptions) -> dict[str, Any]:
    return asyncio.run(_fly_live(scenario, opts))


async def _fly_live(scenario: Scenario, opts: FlyOptions) -> dict[str, Any]:
    from sitl.mock_autopilot import MockAutopilot, MockAutopilotConfig
    from sitl.mock_autopilot import VehicleState as MockState
    from sitl.sim_camera import CameraServer, RenderedFrame, SimCamera, prerender

    out = opts.out_dir
    out.mkdir(parents=True, exist_ok=True)
    traj = scenario.trajectory()
    errors = scenario.error_model()
    duration_usec = (
        traj.duration_usec if opts.duration_s is None else min(traj.duration_usec, int(opts.duration_s * 1e6))
    )
    t0: list[int | None] = [None]

    def flight_usec() -> int:
        return 0 if t0[0] is None else max(0, min(duration_usec, monotonic_usec() - t0[0]))

    def state_fn(_now_usec: int) -> MockState:
        s = errors.corrupt(traj.state_at(flight_usec()))
        return MockState(s.pos_ned_m, s.vel_ned_m_s, s.q_wxyz, s.ang_vel_frd_rad_s, s.accel_frd_m_s2, True, True)

    mav_port = _free_port(socket.SOCK_DGRAM)
    relay = None
    ap_port = mav_port  # where the mock autopilot sends: the companion, or the fault relay in front of it
    if opts.faults is not None:
        from sitl.faults import FaultRelay, load_faults

        relay = FaultRelay(load_faults(opts.faults), mav_port,
                           lambda: None if t0[0] is None else (monotonic_usec() - t0[0]) / 1e6, seed=scenario.seed)
        ap_port = relay.autopilot_port
    cam_port = _free_port(socket.SOCK_STREAM)
    session = out / "session.mcap"
    stats_path = out / "companion_stats.json"
    cfg_path = write_companion_config(
        out / "companion.toml",
        scenario,
        mavlink_url=f"udpin://127.0.0.1:{mav_port}",
        camera_url=f"tcp://127.0.0.1:{cam_port}",
        perception_mode=opts.perception,
        model=opts.model.resolve(),
        log_path=session.resolve() if opts.record else None,
        extra=parse_companion_set(opts.companion_set),
    )
    camera = SimCamera(scenario)
    server = CameraServer(camera, "127.0.0.1", cam_port, 0, flight_usec)
    if relay is not None:
        server.frame_filter = relay.plan.camera_filter()
    fusion = None
    profile = fusion_profile(opts.fusion)
    ap_cfg = MockAutopilotConfig(port=ap_port, clock_rate=opts.clock_rate)
    receiver = getattr(getattr(errors, "config", None), "receiver", "standard")
    if receiver in RECEIVER_FIX_TYPE:  # GPS_RAW_INT fix_type as the receiver class reports it (rtk: 6, RTK fixed)
        ap_cfg = replace(ap_cfg, gps=replace(ap_cfg.gps, fix_type=RECEIVER_FIX_TYPE[receiver]))
    if profile is not None:
        from sitl.closed_loop import fusion_for_profile
        from sitl.ekf_fusion import PX4_PROFILES

        ap_cfg = replace(ap_cfg, params={**ap_cfg.params, **PX4_PROFILES[profile]})
        fusion = fusion_for_profile(profile)
    status_at = getattr(errors, "status_at", None)  # the GPS/IMU solution's own EKF resets, in ODOMETRY as PX4 does
    gnss_at = getattr(errors, "gnss_at", None)  # the receiver's raw fix for GPS_RAW_INT, as offline (sitl.offline)

    def gnss_fn(_now_usec: int) -> tuple[np.ndarray, np.ndarray, bool]:
        g = gnss_at(traj.state_at(flight_usec()))  # type: ignore[misc]
        return g.pos_ned_m, g.vel_ned_m_s, g.fix

    autopilot = MockAutopilot(state_fn, ap_cfg, fusion=fusion, ekf_resets=None if status_at is None else (
        lambda _now: status_at(flight_usec()).reset_counter), gnss_fn=None if gnss_at is None else gnss_fn)
    companion_log = (out / "companion.log").open("w")
    cmd = [sys.executable, "-m", "companion.cli.main", "run", "--config", str(cfg_path), "--stats-out", str(stats_path)]
    t_wall = time.perf_counter()
    if relay is not None:
        relay.start()
    autopilot.start()
    proc = subprocess.Popen(
        cmd, stdout=companion_log, stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"}
    )
    try:
        if opts.prerender_camera:  # while the companion starts up
            t_render = time.perf_counter()
            workers = max(1, min(4, os.cpu_count() or 1))
            frames: list[RenderedFrame] = await asyncio.get_running_loop().run_in_executor(
                None, prerender, scenario, min(duration_usec, int(opts.prerender_max_s * 1e6)), workers,
                opts.show_progress, True,  # reuse: frames of an earlier flight of this scenario in this process
            )
            dt_s = time.perf_counter() - t_render
            log.info("%d camera frames rendered in %.1f s (%d processes)", len(frames), dt_s, workers)
            server.frames = frames
        # Wait for the companion's MAVSDK to connect before the clock starts.
        deadline = time.monotonic() + opts.startup_timeout_s
        while not autopilot.companions():
            if proc.poll() is not None:
                raise LinkError(f"companion exited during start-up (rc {proc.returncode}); see {out / 'companion.log'}")
            if time.monotonic() > deadline:
                raise LinkError(
                    f"companion did not connect within {opts.startup_timeout_s:.0f} s; see {out / 'companion.log'}"
                )
            await asyncio.sleep(0.1)
        # The camera's stamps are host-monotonic: frames are stamped t0 + flight time.
        server.t0 = monotonic_usec() + 1_000_000
        await server.start()
        await asyncio.sleep(1.0)
        t0[0] = server.t0
        log.info("flight started (%.0f s)", duration_usec / 1e6)
        while flight_usec() < duration_usec:
            if proc.poll() is not None:
                raise LinkError(f"companion exited mid-flight (rc {proc.returncode}); see {out / 'companion.log'}")
            await asyncio.sleep(0.2)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                await asyncio.get_running_loop().run_in_executor(None, proc.wait, 30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        await server.stop()
        autopilot.stop()
        if relay is not None:
            relay.stop()
        companion_log.close()
    assert t0[0] is not None
    start = t0[0]
    rec = FlightRecord(wall_s=time.perf_counter() - t_wall)
    for e in autopilot.estimates():
        t = e.arrival_time_usec - start
        if 0 <= t <= duration_usec:
            rec.estimates.append(PosedSample(t, Pose.from_quat_wxyz(e.q_wxyz, e.pos_m), e.covariance_6x6()))
            rec.reset_counters.append(e.reset_counter)
    tick = 1_000_000 // 30
    for t in range(0, duration_usec + 1, tick):
        rec.groundtruth.append(PosedSample(t, traj.pose_at(t)))
        rec.telemetry.append(PosedSample(t, errors.corrupt(traj.state_at(t)).T_world_body))
    if opts.record and session.is_file():  # the companion's smoothed telemetry, from its session (same host clock)
        from companion.io import log_schema as ls
        from companion.io.mcap_read import read_session

        try:
            smoothed = read_session(session, topics=[ls.TOPIC_POSE_TELEMETRY]).poses.get(ls.TOPIC_POSE_TELEMETRY, ())
        except TurbineLocError as exc:  # a session the companion could not close: scored without this baseline
            log.warning("smoothed telemetry baseline left out: %s", exc)
            smoothed = ()
        for p in smoothed:
            if 0 <= p.time_usec - start <= duration_usec:
                rec.telemetry_smoothed.append(PosedSample(p.time_usec - start, p.pose))
    stats: dict[str, Any] = json.loads(stats_path.read_text()) if stats_path.is_file() else {}
    rec.keyframes = int(stats.get("keyframes", 0))
    rec.frames = int(stats.get("frames", 0))
    rec.keyframe_latency_ms = [float(x) for x in stats.get("keyframe_latency_ms", [])]
    rec.health_events = [f"{s.text}" for s in autopilot.status_texts()]
    truth = out / "truth.mcap" if opts.record and session.is_file() else None  # SITL channels beside the session
    if truth is not None and write_truth_session(truth, session, start, rec, scenario.scoring_trajectory()) is None:
        truth = None
    closed: dict[str, Any] = {}
    if fusion is not None and profile is not None:
        published = [PosedSample(t - start, Pose.from_quat_wxyz(st.q_wxyz, st.pos_ned_m))
                     for t, st in autopilot.published_states() if 0 <= t - start <= duration_usec]
        closed = closed_loop_report(scenario, profile, published, dict(fusion.stats.__dict__),
                                    fusion.position_reset_count, fusion.yaw_reset_count)
    extra = {
        "mode": "live",
        "fusion": profile,
        **closed,
        "clock_rate": opts.clock_rate,
        "perception": opts.perception,
        "camera_frames_sent": server.sent,
        "camera_frames_skipped": server.skipped,
        "render_ms_p50": float(np.median(server.render_ms)) if server.render_ms else None,
        "camera_prerendered_frames": len(server.frames),
        "session_log": str(session) if opts.record else None,
        # the flight's start on the session's clock: `companion export --time-origin-usec` of it writes TUM files
        # in this report's time base
        "session_time_origin_usec": start,
        "truth_log": None if truth is None else str(truth),
        "companion_exit_code": proc.returncode,
        "estimates_rejected_frame": sum(1 for e in autopilot.estimates() if e.frame != "MAV_FRAME_LOCAL_NED"),
        # arrival - the estimate's own time mapped onto the autopilot's clock (TIMESYNC): how old the autopilot
        # believes each estimate is (p1/p50/p99, ms)
        "estimate_age_ms": {
            k: float(np.percentile(ages, q)) if (ages := [(e.arrival_time_usec - e.synced_time_usec) / 1e3
                                                          for e in autopilot.estimates()]) else None
            for k, q in (("p1", 1), ("p50", 50), ("p99", 99))
        },
    }
    if relay is not None:
        from sitl.fault_report import fault_summary

        extra["faults"] = fault_summary(relay, autopilot, start, traj.pose_at, duration_usec, out)
    return write_outputs(scenario, rec, out, 30.0, extra, opts.plot)


def fly(opts: FlyOptions) -> dict[str, Any]:
    """Fly ``opts.scenario``; returns the report (also written to ``opts.out_dir/report.json``)."""
    scenario = load_scenario(opts.scenario, errors=opts.errors)
    if opts.seed is not None:
        if not 0 <= opts.seed < 2**32:
            raise TurbineLocError(f"--seed must be within [0, 2^32), got {opts.seed}")
        scenario = replace(scenario, seed=opts.seed)
    if opts.offline and opts.faults is not None:
        raise TurbineLocError("--faults needs a live flight (the relay sits in the MAVLink path): drop --offline")
    if opts.perception == "cnn" and not opts.model.is_file():
        raise TurbineLocError(f"{opts.model}: shipped model not found (train one with `companion train`)")
    parse_companion_set(opts.companion_set)  # a malformed override fails before anything flies
    return fly_offline(scenario, opts) if opts.offline else fly_live(scenario, opts)
