"""The telemetry gate against an autopilot whose clock runs 5 % slow (a lockstep simulator, issue 25): a gap of
seconds between two samples moves the app-clock stamp by 5 % of the gap against the autopilot's, and that is not
a stamp to refuse (a live flight at 0.95x stopped its estimates on +53 ms after a 1 s stall)."""

from __future__ import annotations

import pytest

from companion.core.telemetry_gate import TelemetryGate
from companion.io.clock import ClockMapper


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


def _mapped_stream(delays_usec: list[int], dt_usec: int = 20_000) -> list[tuple[int, int]]:
    """(app stamp, autopilot stamp) of 50 Hz samples that arrive ``delays_usec`` late, as the link's
    :class:`companion.io.clock.ClockMapper` stamps them."""
    mapper = ClockMapper(0, name="test")
    out = []
    for k, d in enumerate(delays_usec):
        remote = 5_000_000 + k * dt_usec
        out.append((mapper.map(remote, 100_000_000 + remote + d), remote))
    return out


@pytest.mark.parametrize("late_ms", [60, 150, 300])
def test_a_late_first_sample_at_start_up_is_not_a_bad_stamp(late_ms: int) -> None:
    # A loaded companion (issue 20: 51 of the autopilot's own samples rejected in 2 s of a full-suite run): the first
    # sample arrives late, the rest on time with a few ms of jitter. The mapping stamps the first at its arrival
    # and the second at its own (never after arrival), so the stamp moves back by the first one's delay: the
    # mapping correcting itself, not a sample to refuse (refused, the late first stamp stayed the reference and
    # every right stamp after it was refused for the 1 s of a re-anchor: 51 at 50 Hz).
    jitter = [1_000 + (k * 7_919) % 4_000 for k in range(150)]
    stamps = _mapped_stream([late_ms * 1_000, *jitter])
    gate = TelemetryGate()
    verdicts = [gate.check_attitude(t, (1.0, 0.0, 0.0, 0.0), ap) for t, ap in stamps]
    assert all(v.accepted for v in verdicts), [v.reason for v in verdicts if not v.accepted][:2]
    assert gate.rebased >= 1 and not gate.rejected
    pos = TelemetryGate()  # the position stream alike
    assert all(pos.check_position(t, (0.0, 0.0, -20.0), (0.0, 0.0, 0.0), ap).accepted for t, ap in stamps)


def test_after_the_first_second_a_stamp_step_is_still_refused() -> None:
    stamps = _mapped_stream([1_000 + (k * 7_919) % 4_000 for k in range(60)])
    gate = TelemetryGate()
    assert all(gate.check_attitude(t, (1.0, 0.0, 0.0, 0.0), ap).accepted for t, ap in stamps)
    t, ap = stamps[-1]
    v = gate.check_attitude(t + 20_000 - 150_000, (1.0, 0.0, 0.0, 0.0), ap + 20_000)  # 150 ms back after 1.2 s
    assert not v.accepted and v.field == "ATTITUDE_QUATERNION.time_boot_ms"
    gate.expect_step()  # an announced step starts a new stream: its first second settles again
    assert gate.check_attitude(t + 40_000, (1.0, 0.0, 0.0, 0.0), ap + 40_000).accepted
    assert gate.check_attitude(t + 60_000 - 150_000, (1.0, 0.0, 0.0, 0.0), ap + 60_000).accepted
