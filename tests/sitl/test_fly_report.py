"""The flight report's rate and time-with-estimates figures."""

from __future__ import annotations

from sitl.fly import publish_rate_hz, sending_fraction


def test_sending_fraction_counts_the_time_estimates_arrived():
    period = 33_333
    first_half = [k * period for k in range(150)]  # 0 .. ~5 s at 30 Hz
    assert abs(sending_fraction(first_half, 0, 10_000_000) - 0.5) < 0.01
    with_loss = first_half + [8_000_000 + k * period for k in range(31)]  # 3 s without, then 1 s more
    assert abs(sending_fraction(with_loss, 0, 10_000_000) - 0.6) < 0.01
    assert abs(publish_rate_hz(with_loss) - 30.0) < 0.1  # the gap is not counted in the rate either


def test_sending_fraction_without_estimates_or_flight():
    assert sending_fraction([], 0, 10_000_000) == 0.0
    assert sending_fraction([1_000_000], 0, 10_000_000) == 0.0
    assert sending_fraction([0, 33_333], 5, 5) == 0.0
