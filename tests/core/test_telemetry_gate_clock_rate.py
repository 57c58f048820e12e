"""The telemetry gate against an autopilot whose clock runs 5 % slow (a lockstep simulator, issue 25): a gap of
seconds between two samples moves the app-clock stamp by 5 % of the gap against the autopilot's, and that is not
a stamp to refuse (a live flight at 0.95x stopped its estimates on +53 ms after a 1 s stall)."""

from __future__ import annotations

from companion.core.telemetry_gate import TelemetryGate


def test_a_stall_at_a_slow_autopilot_clock_is_not_a_bad_stamp() -> None:
    gate = TelemetryGate()
    rate = 0.95
    verdicts = []
    for k in [*range(30), *range(60, 90)]:  # 30 Hz of the app's clock, then nothing for 1 s (a stalled thread)
        t_app = k * 33_333
        v = gate.check_position(t_app, (2.4 * k / 30.0, 0.0, -20.0), (2.4, 0.0, 0.0), autopilot_usec=int(t_app * rate))
        verdicts.append(v)
    assert all(v.accepted for v in verdicts), [v.reason for v in verdicts if not v.accepted][:2]


def test_a_stamp_that_jumps_is_still_refused_at_a_slow_clock() -> None:
    gate = TelemetryGate()
    for k in range(30):
        assert gate.check_position(k * 33_333, (2.4 * k / 30.0, 0.0, -20.0), (2.4, 0.0, 0.0),
                                   autopilot_usec=int(k * 33_333 * 0.95)).accepted
    v = gate.check_position(30 * 33_333 + 300_000, (2.4, 0.0, -20.0), (2.4, 0.0, 0.0),
                            autopilot_usec=int(30 * 33_333 * 0.95))  # the app's stamp 300 ms ahead in one sample
    assert not v.accepted and v.field == "LOCAL_POSITION_NED.time_boot_ms"
