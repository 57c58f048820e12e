"""The mock's EKF origin as PX4 sends it, read through the app's MAVSDK link (real MAVSDK, loopback UDP):
GPS_GLOBAL_ORIGIN once when set and when it changes, on request, not while unset; the local frame moves with it."""

from __future__ import annotations

import asyncio
import contextlib
import time
from typing import Any

import numpy as np

from companion.core.frames import GeodeticPoint, ned_to_geodetic
from companion.core.origin import EkfOrigin, same_origin
from companion.io.mavsdk_link import LinkConfig, MavsdkLink
from sitl.mavlink_records import VehicleState
from sitl.mock_autopilot import MockAutopilot, MockAutopilotConfig, constant_state, free_udp_port

HOME = GeodeticPoint(53.5506, 8.5867, 5.0)
STATE = VehicleState(np.array([10.0, 5.0, -30.0]), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3),
                     np.array([0.0, 0.0, -9.80665]))
MOVED = ned_to_geodetic((20.0, -10.0, 0.0), HOME)


async def listen(link: MavsdkLink, seconds: float, during: Any = None) -> tuple[list[EkfOrigin], list[Any]]:
    origins: list[EkfOrigin] = []
    positions: list[Any] = []

    async def pump(gen: Any, out: list[Any]) -> None:
        async with contextlib.aclosing(gen):
            async for x in gen:
                out.append(x)

    tasks = [asyncio.ensure_future(pump(link.origin(), origins)),
             asyncio.ensure_future(pump(link.position(), positions))]
    t0 = time.monotonic()
    while (el := time.monotonic() - t0) < seconds:
        if during is not None:
            during(el, link)
        await asyncio.sleep(0.02)
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
    return origins, positions


def run(mock: MockAutopilot, seconds: float, during: Any = None) -> tuple[list[EkfOrigin], list[Any]]:
    async def main() -> tuple[list[EkfOrigin], list[Any]]:
        cfg = LinkConfig(url=f"udpin://127.0.0.1:{mock.config.port}", connect_timeout_s=8.0, latency_usec=0)
        async with MavsdkLink(cfg) as link:
            return await listen(link, seconds, during)

    return asyncio.run(asyncio.wait_for(main(), seconds + 20.0))


def test_the_origin_comes_once_then_on_request_and_when_it_moves() -> None:
    done: list[str] = []

    def during(el: float, link: MavsdkLink) -> None:
        if el > 0.2 and "fix" not in done:  # the first GNSS fix after boot: PX4 sets its origin
            done.append("fix")
            mock.set_origin(HOME)
        if el > 1.2 and "request" not in done:
            done.append("request")
            link.request_origin()
        if el > 2.0 and "move" not in done:
            done.append("move")
            mock.set_origin(MOVED)

    with MockAutopilot(constant_state(STATE), MockAutopilotConfig(port=free_udp_port(), home=HOME,
                                                                  origin_delay_s=1e6)) as mock:
        origins, positions = run(mock, 3.5, during)
        assert mock.error is None
    points = [o.point for o in origins]
    # set (announced once), the answer to the request, the move (announced once): no 1 Hz repetition
    assert len(points) == 3, points
    assert same_origin(points[0], HOME) and same_origin(points[1], HOME) and same_origin(points[2], MOVED)
    # LOCAL_POSITION_NED is about the origin: 10, 5 about HOME is -10, 15 about MOVED
    assert np.allclose(positions[0].pos_ned_m[:2], (10.0, 5.0), atol=0.01)
    assert np.allclose(positions[-1].pos_ned_m[:2], (-10.0, 15.0), atol=0.01)


def test_no_origin_no_answer() -> None:
    with MockAutopilot(constant_state(STATE), MockAutopilotConfig(port=free_udp_port(), home=HOME,
                                                                  origin_delay_s=1e6)) as mock:
        origins, _ = run(mock, 1.5, lambda el, link: link.request_origin() if el < 0.05 else None)
        assert mock.error is None
        assert mock.received_counts().get("COMMAND_LONG", 0) > 0
    assert origins == []
