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
                   clock_rate=request.param, plot=False))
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
def test_estimate_time_as_the_autopilot_sees_it(report: dict) -> None:
    """The autopilot maps each estimate's ``usec`` onto its clock (TIMESYNC, PX4's ``sync_stamp``): the age it
    sees must be >= 0 and well under PX4's 400 ms EV timeout, at 0.95x and 1.05x alike. The link stamps with its
    TIMESYNC-fitted offset and rate and answers the autopilot's requests on the same clock (MavsdkLink); with
    MAVSDK's offset-only TIMESYNC (one exchange every 5 s) the ages at 0.95x were p1 -48 ms, p99 237 ms."""
    age = report["estimate_age_ms"]
    assert age["p1"] is not None and age["p1"] >= -5.0 and age["p99"] < 150.0, age
