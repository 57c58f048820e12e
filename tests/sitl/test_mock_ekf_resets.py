"""The mock autopilot's ODOMETRY reset_counter counts the navigation solution's own EKF resets, as PX4's does (the
sum of EKF2's quaternion, velocity and position reset counts): read back through the app's link (real MAVSDK)."""

from __future__ import annotations

import asyncio
import contextlib
import time

from companion.io.mavsdk_link import LinkConfig, MavsdkLink
from sitl.mock_autopilot import MockAutopilot, MockAutopilotConfig, VehicleState, constant_state, free_udp_port


def test_odometry_reset_counter_counts_the_ekfs_own_resets() -> None:
    t0: list[int] = []  # set when the link hears the first ODOMETRY
    hover = VehicleState((0.0, 0.0, -10.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                         (0.0, 0.0, -9.81), True, True)
    # two resets of its own, 1 s and 1.5 s after that (a lane switch, a yaw realignment)
    ap = MockAutopilot(constant_state(hover), MockAutopilotConfig(port=free_udp_port()),
                       ekf_resets=lambda now: sum(int(bool(t0) and now - t0[0] > d) for d in (1_000_000, 1_500_000)))

    async def main() -> list[int]:
        seen: list[int] = []
        async with MavsdkLink(LinkConfig(url=f"udpin://127.0.0.1:{ap.config.port}", connect_timeout_s=8.0)) as link:
            gen = link.reset_counter()
            async with contextlib.aclosing(gen):
                async for _t, counter in gen:
                    if not t0:
                        t0.append(time.monotonic_ns() // 1000)
                    seen.append(counter)
                    if counter == 2 or len(seen) > 400:
                        break
        return seen

    with ap:
        seen = asyncio.run(asyncio.wait_for(main(), 20.0))
    assert ap.error is None
    assert seen[-1] == 2 and 0 in seen and 1 in seen
