"""Fixtures shared by the app tests."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

from sitl.mock_autopilot import MockAutopilot, MockAutopilotConfig, constant_state, free_udp_port


@pytest.fixture
def mock_factory(request: pytest.FixtureRequest) -> Iterator[Callable[..., MockAutopilot]]:
    """Started mock autopilots holding the test module's ``STATE`` at its ``HOME`` (keywords: more of
    :class:`MockAutopilotConfig`); each is stopped at the end and must have run without an error."""
    state, home = request.module.STATE, request.module.HOME
    mocks: list[MockAutopilot] = []

    def make(**kw: object) -> MockAutopilot:
        ap = MockAutopilot(constant_state(state), MockAutopilotConfig(port=free_udp_port(), home=home, **kw))  # type: ignore[arg-type]
        ap.start()
        mocks.append(ap)
        return ap

    yield make
    for ap in mocks:
        ap.stop()
        assert ap.error is None
