"""Health state machine: every transition, sending rules, quality and re-initialisation requests."""

from __future__ import annotations

import math

import pytest

from companion.core.health import (
    STATUSTEXT_MAX_CHARS,
    HealthConfig,
    HealthInputs,
    HealthMonitor,
    HealthState,
    HealthStatus,
    KeyframeHealth,
    ReinitCause,
    Severity,
)
from companion.errors import ValidationError

MS = 1000
GOOD = KeyframeHealth(n_points=5, n_lines=30, position_cov_trace_m2=0.3)
FEW = KeyframeHealth(n_points=1, n_lines=2, position_cov_trace_m2=0.3)
CFG = HealthConfig(min_good_keyframes_to_track=2, degraded_after_s=1.5, lost_after_s=4.0)


class Clock:
    """Drives a monitor at 10 Hz ticks with a healthy link unless told otherwise."""

    def __init__(self, monitor: HealthMonitor) -> None:
        self.m = monitor
        self.t = 1_000_000

    def tick(
        self,
        keyframe: KeyframeHealth | None = None,
        visible: float = 1.0,
        heartbeat_age_s: float = 0.2,
        telemetry_age_s: float = 0.02,
        dt_ms: int = 100,
    ) -> HealthStatus:
        self.t += dt_ms * MS
        return self.m.update(HealthInputs(self.t, heartbeat_age_s, telemetry_age_s, visible, keyframe))

    def run(self, seconds: float, **kw: object) -> HealthStatus:
        s = None
        for _ in range(int(round(seconds * 10))):
            s = self.tick(**kw)  # type: ignore[arg-type]
        assert s is not None
        return s


def _tracking() -> Clock:
    c = Clock(HealthMonitor(CFG))
    c.tick()
    c.tick(GOOD)
    s = c.tick(GOOD)
    assert s.state is HealthState.TRACKING
    return c


def test_startup_waits_for_autopilot_then_turbine_then_tracks():
    c = Clock(HealthMonitor(CFG))
    s = c.tick(heartbeat_age_s=math.inf, telemetry_age_s=math.inf)
    assert s.state is HealthState.WAITING_FOR_AUTOPILOT and not s.send_allowed and s.quality_percent == 0
    assert "heartbeat" in s.reason
    s = c.tick(visible=0.0)
    assert s.state is HealthState.WAITING_FOR_TURBINE and not s.send_allowed
    assert [(e.previous, e.state) for e in s.events] == [
        (HealthState.WAITING_FOR_AUTOPILOT, HealthState.WAITING_FOR_TURBINE)
    ]
    assert s.reason == "turbine not in view"
    s = c.tick(GOOD)
    assert s.state is HealthState.WAITING_FOR_TURBINE  # one good keyframe is not enough
    s = c.tick(GOOD)
    assert s.state is HealthState.TRACKING and s.send_allowed and not s.reinitialise
    assert s.events[0].severity is Severity.INFO and s.quality_percent > 80


def test_bad_keyframes_degrade_then_good_recovers():
    c = _tracking()
    s = c.tick(FEW)
    assert s.state is HealthState.TRACKING
    s = c.tick(FEW)
    assert s.state is HealthState.DEGRADED and s.send_allowed and s.quality_percent <= 50
    assert s.events[0].severity is Severity.WARNING and "bad keyframes" in s.events[0].reason
    s = c.tick(GOOD)
    assert s.state is HealthState.TRACKING and not s.reinitialise and s.events[0].reason == "recovered"


def test_rejected_or_uncertain_keyframes_are_not_good():
    m = HealthMonitor(CFG)
    assert m.keyframe_is_good(GOOD)
    assert not m.keyframe_is_good(KeyframeHealth(5, 30, 0.3, gate_accepted=False))
    assert not m.keyframe_is_good(KeyframeHealth(5, 30, 10.0))
    assert not m.keyframe_is_good(KeyframeHealth(5, 30, math.nan))
    assert not m.keyframe_is_good(KeyframeHealth(5, 30, math.inf))
    assert m.keyframe_quality(KeyframeHealth(5, 30, 0.0)) == pytest.approx(100.0)
    assert m.keyframe_quality(KeyframeHealth(3, 0, 0.0)) == pytest.approx(10.0)


def test_no_good_keyframe_degrades_by_time():
    c = _tracking()
    s = c.run(1.4)
    assert s.state is HealthState.TRACKING
    q_early = s.quality_percent
    s = c.run(0.2)
    assert s.state is HealthState.DEGRADED and "no good keyframe" in s.reason
    assert s.quality_percent < q_early


def test_turbine_leaves_view_sending_stops_comes_back_reinitialises():
    c = _tracking()
    s = c.tick(visible=0.0)
    assert s.state is HealthState.DEGRADED and s.send_allowed and s.reason == "turbine out of view"
    s = c.run(3.8, visible=0.0)  # 3.9 s since the last good keyframe: still within lost_after_s
    assert s.state is HealthState.DEGRADED and s.send_allowed
    s = c.tick(visible=0.0)
    s = c.tick(visible=0.0)
    assert s.state is HealthState.LOST and not s.send_allowed and s.quality_percent == 0
    assert s.events[-1].severity is Severity.ERROR
    s = c.run(5.0, visible=0.0)
    assert s.state is HealthState.LOST and not s.send_allowed and not s.events
    # Back in view: one good keyframe is not enough, two are; re-initialisation is requested once.
    s = c.tick(GOOD)
    assert s.state is HealthState.LOST and not s.send_allowed
    s = c.tick(GOOD)
    assert s.state is HealthState.TRACKING and s.send_allowed and s.reinitialise
    assert s.reinit_cause is ReinitCause.TRACKING_LOST
    assert "reinit" in s.events[0].reason
    s = c.tick(GOOD)
    assert s.state is HealthState.TRACKING and not s.reinitialise and s.reinit_cause is None


def test_good_keyframes_far_apart_do_not_count_as_consecutive():
    c = Clock(HealthMonitor(CFG))
    c.tick()
    c.tick(GOOD)
    c.run(2.0)
    s = c.tick(GOOD)
    assert s.state is HealthState.WAITING_FOR_TURBINE
    s = c.tick(GOOD)
    assert s.state is HealthState.TRACKING


def test_link_loss_stops_sending_and_reinitialises_on_return():
    c = _tracking()
    s = c.tick(GOOD, heartbeat_age_s=3.5)
    assert s.state is HealthState.WAITING_FOR_AUTOPILOT and not s.send_allowed
    assert s.events[0].previous is HealthState.TRACKING
    s = c.tick(GOOD)
    assert s.state is HealthState.WAITING_FOR_TURBINE
    s = c.tick(GOOD)
    assert s.state is HealthState.TRACKING and s.reinitialise
    assert s.reinit_cause is ReinitCause.LINK_LOST  # the autopilot may have reset its frame: no carried correction


def test_stale_telemetry_stops_sending():
    c = _tracking()
    s = c.tick(GOOD, telemetry_age_s=0.8)
    assert s.state is HealthState.WAITING_FOR_AUTOPILOT and not s.send_allowed
    assert "telemetry" in s.reason


def test_lost_from_tracking_without_keyframes():
    c = _tracking()
    events = [e for _ in range(41) for e in c.tick().events]
    assert [(e.previous, e.state) for e in events] == [
        (HealthState.TRACKING, HealthState.DEGRADED),
        (HealthState.DEGRADED, HealthState.LOST),
    ]
    s = c.tick()
    assert s.state is HealthState.LOST and not s.send_allowed and s.quality_percent == 0


def test_event_text_fits_statustext_and_inputs_are_checked():
    c = Clock(HealthMonitor(CFG))
    s = c.tick(heartbeat_age_s=1e12)
    s = c.tick()
    for e in s.events:
        assert len(e.text) <= STATUSTEXT_MAX_CHARS and e.text.startswith("TL ")
    with pytest.raises(ValidationError, match="backwards"):
        c.m.update(HealthInputs(c.t - 1, 0.1, 0.01, 1.0))
    with pytest.raises(ValidationError, match="heartbeat_age_s"):
        c.m.update(HealthInputs(c.t + 1, math.nan, 0.01, 1.0))
    with pytest.raises(ValidationError):
        HealthConfig(degraded_after_s=5.0, lost_after_s=4.0)


def _carrying_clock(sigma_m: list[float]) -> tuple[Clock, list[HealthStatus]]:
    """Tracking, then ticks without good keyframes while the carried sigma follows ``sigma_m`` (one per tick)."""
    c = _tracking()
    out = []
    for sig in sigma_m:
        c.t += 100 * MS
        out.append(
            c.m.update(HealthInputs(c.t, 0.2, 0.02, 1.0, FEW, carried_sigma_position_m=sig, carried_sigma_yaw_deg=0.7))
        )
    return c, out


def test_carried_correction_keeps_sending_while_its_sigma_is_trusted():
    # 10 s of bad keyframes (the tower climb with every line covered): past lost_after_s, but the carried
    # correction's sigma (0.6 m growing slowly) stays trusted: DEGRADED, still sending, no reinitialisation.
    _, st = _carrying_clock([0.6 + 0.005 * k for k in range(100)])
    assert all(s.send_allowed for s in st) and not any(s.reinitialise for s in st)
    assert st[-1].state is HealthState.DEGRADED
    assert [e.state for s in st for e in s.events] == [HealthState.DEGRADED]
    assert 0 < st[-1].quality_percent <= 50


def test_carried_correction_lost_when_its_sigma_or_age_exceeds_the_bounds():
    cfg = HealthConfig()
    _, st = _carrying_clock([0.6 + 0.05 * k for k in range(40)])  # passes 1.5 m at the 19th tick
    k_lost = next(i for i, s in enumerate(st) if not s.send_allowed)
    assert 0.6 + 0.05 * k_lost > cfg.max_carried_sigma_position_m >= 0.6 + 0.05 * (k_lost - 1)
    assert st[k_lost].state is HealthState.LOST and "carried sigma" in st[k_lost].reason
    # A steady small sigma is still not carried beyond max_carry_s.
    _, st = _carrying_clock([0.6] * int(cfg.max_carry_s * 10 + 5))
    k_lost = next(i for i, s in enumerate(st) if not s.send_allowed)
    assert k_lost == pytest.approx(cfg.max_carry_s * 10, abs=1)
    # The yaw bound likewise, from degraded_after_s after the last good keyframe on (before, its own covariance
    # vouches for it: no flapping between a good keyframe and the carried bound).
    c = _tracking()
    for k in range(16):
        c.t += 100 * MS
        s = c.m.update(HealthInputs(c.t, 0.2, 0.02, 1.0, FEW, carried_sigma_position_m=0.6, carried_sigma_yaw_deg=3.5))
        assert (s.state is HealthState.LOST) == (k == 15), (k, s.state)
    assert "yaw" in s.reason
    with pytest.raises(ValidationError, match="carried_sigma_position_m"):
        c.m.update(
            HealthInputs(c.t + 1, 0.2, 0.02, 1.0, None, carried_sigma_position_m=math.nan, carried_sigma_yaw_deg=1.0)
        )
