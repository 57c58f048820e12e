"""The closed loop in-process: the app's publisher and telemetry chain with the emulated EKF2 fusing what it sends.

The fast test stands in for the images with a keyframe "graph" that fuses a noisy measurement of the truth
with the app's telemetry pose as its prior (as the real graph's per-keyframe GPS/IMU prior does); everything
else is the real publisher, correction filter, health machine, anchor and emulated EKF2.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from companion.app.pipeline import KeyframeOutput, KeyframeTimings
from companion.app.publisher import EstimatePublisher
from companion.core.correction_filter import CorrectionFilterConfig
from companion.core.frames import (
    Pose,
    euler_rpy_from_rotation,
    quat_wxyz_from_rotation,
    rotation_from_euler_rpy,
    rotation_from_quat_wxyz,
)
from companion.core.gnss_anchor import AnchorConfig
from companion.core.health import HealthConfig, HealthInputs
from companion.core.search import Correspondences
from companion.core.telemetry_filter import SmootherConfig
from companion.io.config import load_config
from companion.io.tum import make_trajectory
from sitl.closed_loop import AppTelemetry, fusion_for_profile, received, run_closed_loop
from sitl.companion_config import write_companion_config
from sitl.mock_autopilot import VehicleState
from sitl.scenario import load_scenario
from sitl.scoring import ape_series, autopilot_accuracy

KEYFRAME_USEC = 200_000
COV_POS_M, COV_YAW_DEG = 0.3, 0.5
LATENCY_TICKS = 3
PUBLISH_USEC = 33_333


def truth_at(t_usec: int) -> VehicleState:
    """A 12 m circle at 1.5 m/s, nose along the track (yaw rate 0.125 rad/s)."""
    t = t_usec * 1e-6
    w = 1.5 / 12.0
    pos = np.array([12.0 * math.cos(w * t), 12.0 * math.sin(w * t), -30.0])
    vel = 1.5 * np.array([-math.sin(w * t), math.cos(w * t), 0.0])
    q = quat_wxyz_from_rotation(rotation_from_euler_rpy(0.0, 0.0, w * t + math.pi / 2))
    return VehicleState(pos, vel, q, np.array([0.0, 0.0, w]), armed=True, in_air=True)


def nav_at(t_usec: int) -> VehicleState:
    """The GPS/IMU solution: drifting 1.5 m and 3 deg over 30 s."""
    s, t = truth_at(t_usec), t_usec * 1e-6
    drift = np.array([1.0, -1.0, 0.3]) * (t / 30.0) + np.array([0.5, 0.3, 0.0])
    R_true = rotation_from_quat_wxyz(s.q_wxyz)
    R = rotation_from_euler_rpy(0.0, 0.0, math.radians(1.0 + 2.0 * t / 30.0)) @ R_true
    return VehicleState(s.pos_ned_m + drift, s.vel_ned_m_s + np.array([1.0, -1.0, 0.3]) / 30.0,
                        quat_wxyz_from_rotation(R), s.ang_vel_frd_rad_s, armed=True, in_air=True)


def yaw(T: Pose) -> float:
    return float(euler_rpy_from_rotation(T.R)[2])


class StandInGraph:
    """The graph's latest keyframe as a Kalman filter on (position, yaw): relative motion from the telemetry
    (world-frame displacement and heading change, 0.03 m and 0.002 rad a step as ``[graph] odom_sigma_*``), the
    telemetry pose as a prior (3 m, 3 deg) and an image measurement of the truth (0.15 m, 0.3 deg)."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.x: np.ndarray | None = None  # (n, e, d, yaw)
        self.P = np.zeros((4, 4))
        self.prev_tel: Pose | None = None

    def keyframe(self, k: int, t: int, T_tel: Pose) -> KeyframeOutput:
        T_true = Pose.from_quat_wxyz(truth_at(t).q_wxyz, truth_at(t).pos_ned_m)
        tel = np.array([*T_tel.t, yaw(T_tel)])
        if self.x is None or self.prev_tel is None:
            self.x, self.P = tel.copy(), np.diag([3.0**2] * 3 + [math.radians(3.0) ** 2])
        else:
            d = tel - np.array([*self.prev_tel.t, yaw(self.prev_tel)])
            d[3] = (d[3] + math.pi) % (2 * math.pi) - math.pi
            self.x = self.x + d
            self.P = self.P + np.diag([0.03**2] * 3 + [0.002**2])
            self._update(tel, np.array([3.0**2] * 3 + [math.radians(3.0) ** 2]))
        self.prev_tel = T_tel
        meas = np.array([*(T_true.t + self.rng.normal(0.0, 0.15, 3)), yaw(T_true) + self.rng.normal(0.0, 0.005)])
        self._update(meas, np.array([0.15**2] * 3 + [0.005**2]))
        r, pi, _ = euler_rpy_from_rotation(T_true.R)
        T_opt = Pose(rotation_from_euler_rpy(r, pi, float(self.x[3])), self.x[:3].copy())
        # the covariance the real graph reports for a keyframe (its marginal: decimetres, a few tenths of a degree)
        cov = np.diag([COV_POS_M**2] * 3 + [math.radians(0.2) ** 2] * 2 + [math.radians(COV_YAW_DEG) ** 2])
        z = np.zeros((7, 4, 4), np.float32)
        return KeyframeOutput(k, t, k, T_tel, T_tel, T_opt, cov, 6, 60, False, k == 0, 1.0, z, z,
                              Correspondences.empty(), KeyframeTimings(0, 0, 0, 0))

    def _update(self, z: np.ndarray, var: np.ndarray) -> None:
        assert self.x is not None
        y = z - self.x
        y[3] = (y[3] + math.pi) % (2 * math.pi) - math.pi
        K = self.P @ np.linalg.inv(self.P + np.diag(var))
        self.x = self.x + K @ y
        self.P = (np.eye(4) - K) @ self.P


def fly_closed_loop(anchor: AnchorConfig | None, profile: str = "B", duration_s: float = 40.0) -> dict[str, float]:
    rng = np.random.default_rng(3)
    fusion = fusion_for_profile(profile)
    app = AppTelemetry(anchor, SmootherConfig())
    # The earlier correction filter (fusing keyframes, no wander), where counting the fused telemetry twice shows:
    # with the default filter (adopting each keyframe's correction, Gauss-Markov wander) "today" measured as good
    # as anchored here (yaw 0.11 vs 0.11 deg, position 0.10 vs 0.10 m; engineer F, surgical edit).
    filt = CorrectionFilterConfig(fuse_keyframes=True, wander_sigma_position_m=0.0, wander_sigma_yaw_deg=0.0)
    pub = EstimatePublisher(filt, HealthConfig())
    pos_err, yaw_err, nees_p, nees_y, beyond3, ap_err = [], [], [], [], 0, []
    ticks = sent = 0
    k = 0
    next_fix = 0
    graph = StandInGraph(rng)
    pending: list[tuple[int, KeyframeOutput]] = []
    for t in range(0, int(duration_s * 1e6), PUBLISH_USEC):
        nav = nav_at(t)
        if t >= next_fix:
            fusion.on_gps(t)
        ap = fusion.correct(t, nav)
        tel = app.feed(t, ap, nav.pos_ned_m, nav.ang_vel_frd_rad_s, fusion.reset_counter)
        next_fix = next_fix + 200_000 if t >= next_fix else next_fix
        if t % KEYFRAME_USEC < PUBLISH_USEC:  # computed now, delivered LATENCY_TICKS later (live: 50-110 ms)
            pending.append((t + LATENCY_TICKS * PUBLISH_USEC, graph.keyframe(k, t, tel)))
            k += 1
        while pending and pending[0][0] <= t:
            pub.on_keyframe(pending.pop(0)[1], HealthInputs(t, 0.0, 0.0, 1.0))
        pub.tick(HealthInputs(t, 0.0, 0.0, 1.0))
        est = pub.estimate(t, tel)
        T_true = Pose.from_quat_wxyz(truth_at(t).q_wxyz, truth_at(t).pos_ned_m)
        ap_err.append(float(np.linalg.norm(ap.pos_ned_m[:2] - T_true.t[:2])))
        if est is not None:
            fusion.on_estimate(received(est, t))
            app.sent(t)
        if t < 5_000_000:
            continue
        ticks += 1
        if est is None:
            continue
        sent += 1
        e = est.T_world_body.t - T_true.t
        ey = (yaw(est.T_world_body) - yaw(T_true) + math.pi) % (2 * math.pi) - math.pi
        pos_err.append(float(np.linalg.norm(e)))
        yaw_err.append(math.degrees(ey))
        C = est.covariance_6x6
        nees_p.append(float(e @ np.linalg.solve(C[:3, :3], e)))
        nees_y.append(ey**2 / C[5, 5])
        beyond3 += int(nees_p[-1] > 14.16 or nees_y[-1] > 9.0)  # 3 sigma: chi2(3) 0.9973, chi2(1)
    return {
        "pos_rmse_m": float(np.sqrt(np.mean(np.square(pos_err)))) if pos_err else math.inf,
        "yaw_rmse_deg": float(np.sqrt(np.mean(np.square(yaw_err)))) if yaw_err else math.inf,
        "sent": sent / max(ticks, 1),
        "nees_pos": float(np.mean(nees_p)) if nees_p else math.inf,
        "nees_yaw": float(np.mean(nees_y)) if nees_y else math.inf,
        "beyond_3sigma": float(beyond3),
        "autopilot_h_max_m": float(np.max(ap_err[int(10e6 / PUBLISH_USEC):])),
    }


@pytest.mark.parametrize("profile", ["B", "C"])
def test_fused_corrections_are_not_counted_twice(profile: str) -> None:
    today = fly_closed_loop(None, profile)  # the app takes the fused telemetry as its GPS/IMU pose
    fixed = fly_closed_loop(AnchorConfig(), profile)
    print(profile, "today", today, "\nanchored", fixed)
    assert fixed["pos_rmse_m"] < 0.3 and fixed["yaw_rmse_deg"] < 0.5 and fixed["sent"] > 0.95
    assert fixed["beyond_3sigma"] == 0
    assert today["yaw_rmse_deg"] > 2 * fixed["yaw_rmse_deg"] or today["pos_rmse_m"] > 2 * fixed["pos_rmse_m"]


SCENARIO_CI = Path(__file__).resolve().parents[1] / "fixtures" / "scenario_ci.toml"


@pytest.mark.parametrize("profile", ["B", "C"])
def test_a_short_offline_flight_keeps_the_estimate_and_the_autopilot_right(tmp_path: Path, profile: str) -> None:
    """The real pipeline (oracle heatmaps), publisher, telemetry intake and anchor on simulated time, the emulated
    EKF2 fusing every estimate. B: GNSS lon/lat fused too, the EV bias estimator absorbs the app's corrections,
    so the autopilot stays GNSS-anchored (no worse than without fusion). C: GNSS lon/lat off, so the
    autopilot's horizontal position comes from the app alone and stays on the truth."""
    sc = load_scenario(SCENARIO_CI)
    cfg = load_config(write_companion_config(tmp_path / "c.toml", sc, mavlink_url="udpin://127.0.0.1:14540",
                                             camera_url="tcp://127.0.0.1:5600", perception_mode="oracle"))
    rec, loop = run_closed_loop(sc, cfg, profile, 12.0)
    ap = autopilot_accuracy(sc.trajectory(), make_trajectory(
        "autopilot", [s.t_usec for s in loop.autopilot], [s.T_world_body for s in loop.autopilot]))
    est = make_trajectory("estimate", [s.t_usec for s in rec.estimates], [s.T_world_body for s in rec.estimates])
    tel = make_trajectory("telemetry", [s.t_usec for s in rec.telemetry], [s.T_world_body for s in rec.telemetry])
    t_rmse, r_rmse = ape_series(sc.trajectory(), est).rmse()
    tel_rmse, _ = ape_series(sc.trajectory(), tel).rmse()
    print(profile, "estimate", t_rmse, r_rmse, "autopilot", ap, "telemetry", tel_rmse, "sent",
          len(rec.estimates) / rec.publish_ticks)
    assert loop.fusion_stats["position_accepted"] > 100 and loop.fusion_stats["position_rejected"] == 0
    assert rec.estimates_guarded == 0  # the intake's guard never doubted the fused telemetry
    assert t_rmse is not None and t_rmse < 0.3 and r_rmse is not None and r_rmse < 0.5
    assert ap["ape_translation_rmse_m"] is not None and tel_rmse is not None
    # the autopilot's fused pose no worse than without fusion: in B the bias estimator leaves it on GNSS, within
    # 3 % of the GPS/IMU pose (0.703 against 0.686 m here, where the CI scenario's GPS/IMU error is mostly
    # fast noise the EKF's slow correction cannot follow; 1.340 against 1.398 m over the default 90 s flight)
    assert ap["ape_translation_rmse_m"] <= (1.05 if profile == "B" else 1.0) * tel_rmse
    if profile == "C":
        assert loop.position_resets >= 1
        assert ap["horizontal_max_after_10s_m"] is not None and ap["horizontal_max_after_10s_m"] < 0.5
    else:
        assert loop.position_resets == 0  # the bias estimator takes the start of fusion, not a reset


def test_the_matrix_flies_each_flight_open_and_closed_loop() -> None:
    from companion.errors import TurbineLocError
    from sitl.matrix import MatrixOptions, format_matrix, plan_jobs, summarise, summarise_report

    jobs = plan_jobs(MatrixOptions(scenarios=("onshore_default",), profiles=("benign",), fusions=(None, "B", "C")))
    assert [j.row_profile for j in jobs] == ["benign", "benign+B", "benign+C"]
    assert jobs[2].out_dir.parts[-2] == "benign+C"
    row = summarise_report({"ape_translation_rmse_m": {"telemetry": 1.0, "estimate": 0.2},
                            "ape_rotation_rmse_deg": {"telemetry": 1.0, "estimate": 0.2},
                            "covariance_consistency": {"beyond_3sigma": 0},
                            "autopilot_fused": {"horizontal_max_after_10s_m": 0.3, "ape_translation_rmse_m": 0.25}})
    assert (row["autopilot_h_max_m"], row["autopilot_m"], row["beyond_3sigma"]) == (0.3, 0.25, 0)
    # the table shows the closed loop's goals: the 3-sigma count and the autopilot's pose (worst flight's AP h max)
    flights = [{"scenario": "onshore_default", "profile": "benign+C", "seed": 1, **row},
               {"scenario": "onshore_default", "profile": "benign+C", "seed": 2, **row, "autopilot_h_max_m": 0.7,
                "beyond_3sigma": 2}]
    means = summarise(flights)["benign+C"]
    assert (means["autopilot_h_max_m"], means["beyond_3sigma"]) == (0.7, 2)
    table = format_matrix(flights, summarise(flights))
    assert ">3sig" in table and "AP m" in table and "AP h max" in table and "0.250" in table
    with pytest.raises(TurbineLocError, match="--fusion"):
        MatrixOptions(fusions=("D",))
