"""sitl.offline: how long good corrections were refused (the report's ``refused_good_corrections_*``)."""

from __future__ import annotations

import numpy as np

from companion.core.frames import Pose
from sitl.offline import FlightRecord, refused_good_correction

S = 1_000_000


def test_refused_good_corrections_are_timed_until_the_next_keyframe_taken():
    rec = FlightRecord()
    # refused-good 1.0-2.0 s (then taken at 2.5 s), refused-but-bad at 3 s (not counted), refused-good 4-6 s
    # up to the flight's last keyframe.
    rec.keyframe_refusals = [
        (0, False, False),
        (1 * S, True, True),
        (2 * S, True, True),
        (int(2.5 * S), False, True),
        (3 * S, True, False),
        (int(3.5 * S), False, False),
        (4 * S, True, True),
        (6 * S, True, True),
    ]
    r = rec.refused_good_corrections()
    assert r == {"refused_good_corrections_s": 3.5, "refused_good_corrections_max_s": 2.0, "refused_good_keyframes": 4}
    assert FlightRecord().refused_good_corrections()["refused_good_corrections_s"] == 0.0


def test_a_correction_is_good_only_when_clearly_nearer_the_truth():
    from companion.app.pipeline import KeyframeOutput, KeyframeTimings
    from companion.core.search import Correspondences

    truth = Pose.identity()
    sent = Pose(np.eye(3), np.array([3.0, 0.0, 0.0]))  # 3 m off

    def kf(T: Pose, refused_fit: Pose | None) -> KeyframeOutput:
        e = np.zeros((7, 2, 2), np.float32)
        return KeyframeOutput(
            0, 0, 0, sent, sent, T, np.eye(6), 0, 20, False, False, 0.5, e, e, Correspondences.empty(),
            KeyframeTimings(0, 0, 0, 0), image_rejected=refused_fit is not None, T_world_body_refused=refused_fit,
        )  # fmt: skip

    near = Pose(np.eye(3), np.array([0.2, 0.0, 0.0]))
    # the graph's gate refused the image's fit, which was right: refused and good
    assert refused_good_correction(kf(sent, near), True, sent, truth) == (True, True)
    # the filter refused the graph's pose near the truth: refused and good
    assert refused_good_correction(kf(near, None), False, sent, truth) == (True, True)
    # a refused correction no better than what was sent is not good; an accepted one is not refused
    assert refused_good_correction(kf(Pose(np.eye(3), np.array([2.5, 0.0, 0.0])), None), False, sent, truth) == (
        True,
        False,
    )
    assert refused_good_correction(kf(near, None), True, sent, truth) == (False, True)


def test_offline_telemetry_takes_the_live_intake_so_a_wild_sample_never_reaches_a_pose():
    """Offline flights feed the autopilot's streams through the same TelemetryIntake as companion run (gate, then
    smoother, then buffer), at the mock autopilot's rates: one junk LOCAL_POSITION_NED (issue 20: x 955 m) is
    rejected and doubted, and no pose built on the buffer carries it."""
    from dataclasses import replace
    from types import SimpleNamespace

    from companion.core.telemetry_filter import SmootherConfig
    from companion.core.telemetry_gate import TelemetryGateConfig
    from sitl.mock_autopilot import circle_state
    from sitl.offline import _OfflineTelemetry, health_inputs

    circle = circle_state((0.0, 0.0, -30.0), radius_m=15.0, period_s=40.0, t0_usec=0)
    wild_at = 1_000_000

    class Traj:
        def state_at(self, t_usec: int):
            s = circle(t_usec)
            return replace(s, pos_ned_m=np.array([955.0, 0.0, -30.0])) if t_usec == wild_at else s

    class Errors:
        def corrupt(self, s):
            return s

    config = SimpleNamespace(smoother=SmootherConfig(), telemetry=TelemetryGateConfig(),
                             output=SimpleNamespace(max_telemetry_age_s=0.3))
    tel = _OfflineTelemetry(Traj(), Errors(), config)  # type: ignore[arg-type]
    tel.feed(2 * S)
    assert tel.intake.rejected == 1
    # 0-2 s at 30 Hz (less the junk) and 50 Hz
    assert len(tel.intake.buffer._pos) == 60 and len(tel.intake.buffer._att) == 101
    for t in range(0, 2 * S, 10_000):
        look = tel.intake.buffer.pose_at(t)
        assert look.T_world_body is not None and np.linalg.norm(look.T_world_body.t - circle(t).pos_ned_m) < 0.2
    assert tel.intake.guard(wild_at + 100_000).inflation_6x6 is not None  # doubted: the covariance grows
    assert health_inputs(tel.intake, 2 * S, 0.5).telemetry_age_s == 0.0
