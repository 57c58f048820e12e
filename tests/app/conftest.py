"""Fixtures shared by the app tests."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from sitl.mock_autopilot import MockAutopilot, MockAutopilotConfig, constant_state, free_udp_port

SCENARIO = Path(__file__).resolve().parents[1] / "fixtures" / "scenario_ci.toml"


@pytest.fixture(scope="session")
def live_session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``session.mcap`` of one real 6 s live ``sitl fly`` (mock PX4 over MAVLink, `companion run` as a subprocess,
    oracle perception, no flight plot), shared by test_replay and test_report (one live flight fewer in the
    suite); its folder (companion.toml beside it) is read, never written, by the tests."""
    from sitl.fly import FlyOptions, fly

    out = tmp_path_factory.mktemp("fly_live_session")
    fly(FlyOptions(scenario=str(SCENARIO), out_dir=out, perception="oracle", duration_s=6.0, plot=False))
    return out / "session.mcap"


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
