"""``sitl fly --seed``: the same scenario with another GPS/IMU error realisation (and scenery)."""

from __future__ import annotations

from pathlib import Path

import pytest

from companion.errors import TurbineLocError
from sitl.fly import FlyOptions, fly


def _offline(tmp: Path, seed: int | None) -> dict:  # type: ignore[type-arg]
    opts = FlyOptions(offline=True, perception="oracle", duration_s=2.0, record=False, out_dir=tmp, seed=seed,
                      plot=False)
    return fly(opts)


def test_seed_replaces_the_scenarios_error_realisation(tmp_path: Path):
    own, other = _offline(tmp_path / "own", None), _offline(tmp_path / "other", 5)
    assert own["seed"] == 1 and other["seed"] == 5
    tel = [r["ape_translation_rmse_m"]["telemetry"] for r in (own, other)]
    assert tel[0] != tel[1]
    assert _offline(tmp_path / "again", 5)["ape_translation_rmse_m"] == other["ape_translation_rmse_m"]
    with pytest.raises(TurbineLocError, match="--seed"):
        _offline(tmp_path / "bad", -1)
