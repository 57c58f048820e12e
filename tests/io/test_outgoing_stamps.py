"""Outgoing estimate stamps against an autopilot whose clock runs 5 % slow or fast (issue 25): real MAVSDK over
loopback UDP, the mock autopilot mapping each estimate's ``usec`` onto its clock through TIMESYNC as PX4's
``sync_stamp`` does. The link answers the autopilot's TIMESYNC requests and stamps its estimates on one clock,
fitted in offset and rate (MavsdkLink, ClockMapper.to_remote); MAVSDK's offset-only exchange every 5 s let the
stamps drift up to 250 ms at 0.95x."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from companion.io.clock import monotonic_usec
from companion.io.mavsdk_link import LinkConfig, MavsdkLink
from sitl.mock_autopilot import MockAutopilot, MockAutopilotConfig, circle_state, free_udp_port

AGE_USEC = 40_000  # each pose is valid 40 ms before it is sent (a frame's capture time)


@pytest.mark.parametrize("rate", [0.95, 1.05])
def test_the_autopilot_sees_each_estimate_at_its_capture_time(rate: float) -> None:
    ap = MockAutopilot(circle_state(), MockAutopilotConfig(port=free_udp_port(), clock_rate=rate))
    sent: list[int] = []

    async def main() -> tuple[float | None, int]:
        async with MavsdkLink(LinkConfig(url=f"udpin://127.0.0.1:{ap.config.port}", connect_timeout_s=8.0)) as link:
            # the mock's TIMESYNC filter converges after 5 answers (10 Hz): wait for it, as a flight would
            assert await asyncio.to_thread(ap.wait_for, lambda m: m.timesync_offset_usec is not None, 8.0)
            t_end = time.monotonic() + 7.0  # more than one of MAVSDK's 5 s exchange periods
            while time.monotonic() < t_end:
                t = monotonic_usec() - AGE_USEC
                sent.append(t)  # x carries the estimate's index
                await link.send_vision_position_estimate(t, [float(len(sent) - 1), 2.0, -3.0], [0.0, 0.0, 0.5], None)
                await asyncio.sleep(0.05)
            await asyncio.to_thread(ap.wait_for, lambda m: len(m.estimates()) >= len(sent), 2.0)
            return link.autopilot_clock[0], link.timesync_answers_sent

    with ap:
        fitted_rate, answers = asyncio.run(main())
        est = ap.estimates()
    assert ap.error is None
    assert fitted_rate == pytest.approx(rate, abs=2e-3)
    assert answers > 20  # the link answered the mock's requests itself
    assert len(est) >= 0.9 * len(sent)
    # the estimate's usec as the mock maps it onto the host clock, against the capture time it was stamped with
    errors = np.array([e.synced_time_usec - sent[round(e.pos_m[0])] for e in est], dtype=np.float64)
    assert np.max(np.abs(errors)) < 10_000, (rate, np.percentile(errors, [0, 50, 100]))
    ages = np.array([e.arrival_time_usec - e.synced_time_usec for e in est])
    assert ages.min() >= AGE_USEC - 10_000, (rate, ages.min())
