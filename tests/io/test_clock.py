"""ClockMapper: offset and rate of the autopilot's clock from jittered arrivals; reboots and clock steps."""

from __future__ import annotations

import numpy as np
import pytest

from companion.errors import ValidationError
from companion.io.clock import ClockMapper, lower_envelope_fit, monotonic_usec
from companion.io.telemetry import ClockMapper as ReExported


def _simulate(rate: float, seconds: float = 40.0, hz: float = 50.0, seed: int = 1, ms_stamps: bool = True,
              latency_usec: int = 0) -> tuple[ClockMapper, list[int], list[int]]:
    """An autopilot clock running at ``rate`` x the companion's (a lockstep simulator), samples sent at
    ``hz`` of companion time, each delayed by 0.5 ms plus exponential jitter (mean 3 ms) and 2 % of them by
    20-80 ms more (a busy callback thread). Returns the mapper, the mapping errors (us) and the times (us)."""
    rng = np.random.default_rng(seed)
    m = ClockMapper(latency_usec=latency_usec)
    boot = 7_000_000_000  # the companion clock at the autopilot's boot
    errors, times = [], []
    for k in range(int(seconds * hz)):
        t_true = boot + 3_000_000 + int(k * 1e6 / hz)  # companion time the sample was taken
        remote = int((t_true - boot) * rate)
        if ms_stamps:  # ATTITUDE_QUATERNION.time_boot_ms: MAVSDK gives ms * 1000
            remote = (remote // 1000) * 1000
        delay = 500 + int(rng.exponential(3000))
        if rng.random() < 0.02:
            delay += int(rng.uniform(20_000, 80_000))
        mapped = m.map(remote, t_true + delay)
        assert mapped <= t_true + delay - latency_usec  # never after its arrival
        truth = boot + remote / rate  # when the autopilot's clock read `remote`
        errors.append(int(mapped + latency_usec - truth))
        times.append(t_true - boot)
    return m, errors, times


@pytest.mark.parametrize("rate", [0.95, 0.975, 1.0, 1.05])
def test_maps_within_a_few_ms_for_rates_up_to_5_percent(rate: float) -> None:
    m, errors, times = _simulate(rate)
    settled = np.array([e for e, t in zip(errors, times, strict=True) if t > 5_000_000])
    # minimum delay 0.5 ms + up to 1 ms lost to time_boot_ms truncation: the mapping sits within 3 ms
    assert np.max(np.abs(settled)) < 3_000, (rate, np.max(np.abs(settled)))
    assert m.rate == pytest.approx(rate, abs=2e-4)
    assert m.resets == 0


def test_first_seconds_are_bounded_too() -> None:
    # before a rate is fitted (< 1 s of samples) the minimum offset is used: off by at most rate error x 1 s
    _, errors, times = _simulate(0.95)
    early = [abs(e) for e, t in zip(errors, times, strict=True) if t <= 5_000_000]
    assert max(early) < 60_000


def test_a_window_minimum_would_have_been_250_ms_early() -> None:
    """The mapping this replaces (min of arrival - remote over 10 s) against a 2.5 % slow clock."""
    rate = 0.975
    offs = [int(1e9 + t - t * rate) for t in range(0, 20_000_000, 20_000)]  # arrival - remote, no jitter
    window_min = min(offs[-500:])
    assert offs[-1] - window_min > 240_000  # what issue 25 measured: attitude stamped ~250 ms early
    m = ClockMapper()
    for t, o in zip(range(0, 20_000_000, 20_000), offs, strict=True):
        mapped = m.map(int(t * rate), int(t * rate) + o)
    assert abs(mapped - (int(t * rate) + offs[-1])) < 1_000


def test_reports_offset_and_rate() -> None:
    m = ClockMapper()
    assert m.rate is None and m.offset_usec is None and m.fit is None
    for k in range(300):
        remote = 1_000_000 + 20_000 * k
        m.map(remote, 5_000_000 + int(remote / 1.02) + 700)
    assert m.rate == pytest.approx(1.02, abs=1e-4)
    assert m.offset_usec == pytest.approx(5_000_000 + 700 + int(remote / 1.02) - remote, abs=50)
    assert m.fit is not None and m.fit.points > 50


def test_reboot_resets() -> None:
    m, _, _ = _simulate(1.0, seconds=5.0)
    assert m.map(1000, 9_000_000_000) == 9_000_000_000  # clock back to ~0: a fresh estimate from arrival
    assert m.resets == 1
    assert m.rate == 1.0


def test_a_single_wild_sample_stays_out_of_the_fit() -> None:
    m = ClockMapper()
    for k in range(200):
        m.map(20_000 * k, 1_000_000 + 20_000 * k)
    wild = m.map(200 * 20_000 + 900_000_000, 1_000_000 + 200 * 20_000)  # timestamp 900 s ahead
    assert wild <= 1_000_000 + 200 * 20_000
    assert m.outliers == 1 and m.resets == 0
    assert m.map(201 * 20_000, 1_000_000 + 201 * 20_000) == 1_000_000 + 201 * 20_000
    assert m.offset_usec == 1_000_000


def test_a_clock_step_is_learnt_after_five_samples() -> None:
    m = ClockMapper()
    for k in range(200):
        m.map(20_000 * k, 1_000_000 + 20_000 * k)
    step = 500_000  # the autopilot's clock jumps 0.5 s ahead (e.g. a sim restart from a checkpoint)
    out = [m.map(20_000 * k + step, 1_000_000 + 20_000 * k) for k in range(200, 220)]
    assert m.resets == 1
    assert out[-1] == 1_000_000 + 20_000 * 219


def test_late_bursts_are_only_delays() -> None:
    """A loaded computer: the callback thread stalls and delivers 25 samples 100-400 ms late, several times. The
    mapping must neither reset nor follow them, and stay monotonic (a task downstream needs increasing times)."""
    rng = np.random.default_rng(2)
    m = ClockMapper()
    last = None
    worst = 0
    for k in range(3000):  # 60 s at 50 Hz
        t_true = 10**9 + 20_000 * k
        delay = 500 + int(rng.exponential(2000))
        if k % 500 >= 300 and k % 500 < 325:
            delay += int(rng.uniform(100_000, 400_000))
        mapped = m.map(20_000 * k, t_true + delay)
        assert last is None or mapped > last
        last = mapped
        if k > 100:
            worst = max(worst, abs(mapped - t_true))
    assert m.resets == 0
    assert worst < 1_500


def test_lower_envelope_fit_ignores_delays_above_it() -> None:
    rng = np.random.default_rng(0)
    xs = list(range(0, 10_000_000, 100_000))
    ys = [100.0 + 0.03 * x + float(rng.exponential(2000)) for x in xs]
    a, b = lower_envelope_fit(xs, ys)
    assert all(a + b * x <= y + 1e-6 for x, y in zip(xs, ys, strict=True))
    assert b == pytest.approx(0.03, abs=2e-4)
    assert lower_envelope_fit([5], [2.0]) == (2.0, 0.0)
    with pytest.raises(ValidationError):
        lower_envelope_fit([], [])


def test_validation_and_reexport() -> None:
    assert ReExported is ClockMapper
    assert monotonic_usec() > 0
    with pytest.raises(ValidationError):
        ClockMapper(latency_usec=-1)
    with pytest.raises(ValidationError):
        ClockMapper(step_samples=0)


def test_removes_jitter_and_detects_reboot() -> None:
    """(Moved from tests/io/test_telemetry.py with the class.) A clock at rate 1 with a 0.8 ms delay floor."""
    rng = np.random.default_rng(3)
    offset = 5_000_000_000  # companion clock - autopilot clock
    m = ClockMapper(latency_usec=1000)
    errors = []
    for k in range(500):
        remote = 2_000_000 + 20_000 * k
        arrival = remote + offset + 800 + int(rng.exponential(3000))  # 0.8 ms floor + jitter
        mapped = m.map(remote, arrival)
        assert mapped <= arrival - 1000
        errors.append(mapped - (remote + offset))
    # the least-delayed arrivals bound the offset: the residual is the floor minus the assumed latency (-200 us),
    # within 0.6 ms while the rate is being learnt (1-4 s) and within 0.1 ms from then on
    assert max(abs(e + 200) for e in errors[50:]) < 600
    assert max(abs(e + 200) for e in errors[200:]) < 100
    assert m.rate == pytest.approx(1.0, abs=1e-5)
    assert m.map(1000, 7_000_000_000) == 1000 + (7_000_000_000 - 1000) - 1000  # reboot: fresh estimate
    assert m.resets == 1


@pytest.mark.parametrize("rate", [0.95, 1.05])
def test_to_remote_inverts_the_mapping_with_the_rate(rate: float) -> None:
    """Outgoing stamps (issue 25): our clock -> the autopilot's, by offset and rate, within a few ms for
    +-5 %; an offset-only mapping would be off by the rate error times the time since its offset was taken."""
    m, _, _ = _simulate(rate, latency_usec=500)
    boot = 7_000_000_000
    for t in (boot + 30_000_000, boot + 42_000_000, boot + 45_000_000):  # within the samples and 2-5 s beyond
        remote = m.to_remote(t)
        assert remote is not None
        truth = (t - boot) * rate
        assert abs(remote - truth) < 3_000, (rate, t, remote - truth)
    assert ClockMapper().to_remote(1_000_000) is None


@pytest.mark.parametrize("rate", [0.95, 1.05])
def test_the_mapping_never_steps_against_the_autopilots_clock(rate: float) -> None:
    """The app's telemetry gate refuses a stamp moving more than 50 ms against the autopilot's from one sample to
    the next; with a 1 s rate-1 phase the first fitted rate moved it 53 ms at 0.95x (a live flight stopped)."""
    _, errors, _ = _simulate(rate)
    moves = np.abs(np.diff(errors))
    assert moves.max() < 10_000, (rate, moves.max())
