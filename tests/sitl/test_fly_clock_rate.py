"""`sitl fly --clock-rate`: the mock autopilot's clock runs 5 % slow or fast (a lockstep simulator's real-time
factor), the companion's ClockMapper learns the rate from message arrival, and the flight tracks (issue 25).

With the previous mapping (minimum of arrival - remote over 10 s) attitude was stamped up to 250 ms early at
0.975x and no estimate was sent (tests/io/test_clock.py reproduces that arithmetic)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sitl.fly import FlyOptions, fly

SCENARIO = Path(__file__).resolve().parents[1] / "fixtures" / "scenario_ci.toml"


@pytest.fixture(scope="module", params=[0.95, 1.05], ids=["rate0.95", "rate1.05"])
def report(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> dict:
    out = tmp_path_factory.mktemp(f"fly_clock_{request.param}")
    fly(FlyOptions(scenario=str(SCENARIO), out_dir=out, perception="oracle", duration_s=8.0, record=False,
                   clock_rate=request.param))
    return json.loads((out / "report.json").read_text())


@pytest.mark.slow
def test_estimates_are_sent_and_track(report: dict) -> None:
    assert report["companion_exit_code"] == 0
    assert report["clock_rate"] in (0.95, 1.05)
    assert report["vision_messages_received"] > 120  # 8 s at 30 Hz, tracking from the first seconds
    assert report["sending_fraction"] > 0.5
    t = report["ape_translation_rmse_m"]
    assert t["estimate"] < 0.5 * t["telemetry"]  # oracle heatmaps: the estimate fixes the GPS/IMU error
    assert report["ape_rotation_rmse_deg"]["estimate"] < 0.5


@pytest.mark.slow
def test_estimate_time_as_the_autopilot_sees_it(report: dict, request: pytest.FixtureRequest) -> None:
    """The autopilot maps each estimate's ``usec`` onto its clock (TIMESYNC, PX4's ``sync_stamp``): the age it
    sees must be >= 0 and well under PX4's 400 ms EV timeout. At 1.05x this held in the runs measured (age
    p1/p50/p99 0/36/56 ms) but nothing guarantees it yet, so only the slow clock is checked."""
    if report["clock_rate"] != 0.95:
        pytest.skip("checked at 0.95x only (see the docstring)")
    request.applymarker(pytest.mark.xfail(strict=True, reason=(
        "outgoing stamps: MAVSDK converts the estimate's time to the autopilot's with an offset-only TIMESYNC "
        "exchange every 5 s, so at 0.95x usec drifts up to 250 ms late between exchanges (measured ages "
        "p1 -48 ms, p99 237 ms); the link must stamp with the ClockMapper's offset and rate")))
    age = report["estimate_age_ms"]
    assert age["p1"] is not None and age["p1"] >= -5.0 and age["p99"] < 150.0, age
