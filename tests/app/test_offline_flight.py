"""The companion pipeline flown offline through a short SITL scenario (real renderer, graph, filter, health)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from companion.io.config import load_config
from sitl.companion_config import write_companion_config
from sitl.offline import FlightRecord, run_offline
from sitl.scenario import load_scenario

SCENARIO = Path(__file__).resolve().parents[1] / "fixtures" / "scenario_ci.toml"


def _fly(tmp: Path, duration_s: float, mode: str = "oracle") -> FlightRecord:
    sc = load_scenario(SCENARIO)
    cfg = load_config(
        write_companion_config(
            tmp / "c.toml",
            sc,
            mavlink_url="udpin://127.0.0.1:14540",
            camera_url="tcp://127.0.0.1:5600",
            perception_mode=mode,
        )
    )
    rec, _ = run_offline(sc, cfg, duration_s)
    return rec


def _errors(rec: FlightRecord) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    gt = {s.t_usec: s.T_world_body for s in rec.groundtruth}
    tel = np.array([np.linalg.norm(s.T_world_body.t - gt[s.t_usec].t) for s in rec.telemetry])
    est = np.array([np.linalg.norm(s.T_world_body.t - gt[s.t_usec].t) for s in rec.estimates])
    t_est = np.array([s.t_usec for s in rec.estimates])
    return tel, est, t_est


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> FlightRecord:
    return _fly(tmp_path_factory.mktemp("fly"), 25.0)


@pytest.mark.slow
def test_estimate_error_far_below_telemetry(flight: FlightRecord):
    tel, est, _ = _errors(flight)
    rmse_tel, rmse_est = np.sqrt(np.mean(tel**2)), np.sqrt(np.mean(est**2))
    assert rmse_est < 0.3
    # 2.5x: this benign scenario's GPS/IMU error starts at zero and grows (0.7 m RMS); the estimator no longer
    # assumes that (the GPS/IMU prior is taken as one persistent offset, ``[graph] telemetry_correlation_s``), so
    # it follows the telemetry less closely where the images see little (measured 0.25 m, 2.9x).
    assert rmse_est < rmse_tel / 2.5
    assert flight.keyframes > 30


@pytest.mark.slow
def test_publishes_at_the_configured_rate_while_tracking(flight: FlightRecord):
    t = np.array([s.t_usec for s in flight.estimates])
    d = np.diff(t)
    assert np.median(d) == pytest.approx(1e6 / 30, rel=0.02)


@pytest.mark.slow
def test_blank_camera_carries_the_correction_without_a_gap(flight: FlightRecord):
    """Scenario: the camera sees fog from 9 s to 15 s. Health degrades gracefully: the carried correction is sent
    on through it (no gap over 200 ms, PX4's EV timeout is 400 ms; no re-initialisation), its covariance grown
    with time and still covering the error."""
    events = " | ".join(flight.health_events)
    assert "-> DEGRADED" in events and "-> LOST" not in events
    times = np.array([s.t_usec for s in flight.estimates]) / 1e6
    assert np.max(np.diff(times)) < 0.2
    assert set(flight.reset_counters) == {0}
    gt = {s.t_usec: s.T_world_body for s in flight.groundtruth}
    fog = [s for s in flight.estimates if 9.5e6 < s.t_usec < 15e6]
    assert fog and all(s.covariance_6x6 is not None for s in fog)
    sig = [float(np.sqrt(np.max(np.diag(s.covariance_6x6)[:3]))) for s in fog]  # type: ignore[index]
    assert sig[-1] > sig[0]  # grown with time
    for s, sg in zip(fog, sig, strict=True):
        assert np.linalg.norm(s.T_world_body.t - gt[s.t_usec].t) < 3.0 * np.sqrt(3.0) * sg


@pytest.mark.slow
def test_offline_runs_are_deterministic(tmp_path: Path):
    a, b = _fly(tmp_path / "a", 6.0), _fly(tmp_path / "b", 6.0)
    assert len(a.estimates) == len(b.estimates) > 0
    for x, y in zip(a.estimates, b.estimates, strict=True):
        assert x.t_usec == y.t_usec
        assert np.array_equal(x.T_world_body.t, y.T_world_body.t)
