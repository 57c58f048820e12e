"""`companion bench-cnn --session`: the keyframe latency breakdown on a real `sitl fly` session (mock PX4 over
MAVLink, camera stream, `companion run` as a subprocess, oracle perception). Timings are reported, not asserted."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from companion.cli.main import main
from sitl.fly import FlyOptions, fly

SCENARIO = Path(__file__).resolve().parents[1] / "fixtures" / "scenario_ci.toml"


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("fly_bench")
    fly(FlyOptions(scenario=str(SCENARIO), out_dir=out, perception="oracle", duration_s=5.0))
    return out / "session.mcap"


def test_breakdown_baseline_against_candidate(session: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    same = tmp_path / "same.json"
    assert main(["bench-cnn", "--session", str(session), "--out", str(same)]) == 0
    out = capsys.readouterr().out
    assert "noise floor" in out and "search" in out and "recorded live" in out
    r = json.loads(same.read_text())
    assert r["baseline"]["keyframes"] == r["candidate"]["keyframes"] == r["recorded"]["keyframes"] > 3
    assert r["candidate_keyframes_equal_baseline"]  # the same config twice: the same estimates
    for stage in ("prior", "cnn", "search", "graph", "total", "cpu", "proc_cpu"):
        assert r["baseline"]["ms"][stage]["p50"] >= 0 and r["candidate_over_baseline"][stage]["p50"] is not None

    other = tmp_path / "other.json"
    assert main(["bench-cnn", "--session", str(session), "--out", str(other),
                 "--set", "graph.prior_sigma_translation_m=3"]) == 0
    r = json.loads(other.read_text())
    assert r["overrides"] == ["graph.prior_sigma_translation_m=3"]
    assert not r["candidate_keyframes_equal_baseline"]  # the override reached the candidate's graph alone


@pytest.mark.parametrize("bad", ["graph.no_such_key=1", "graph.prior_sigma_translation_m='x'", "nodot=1"])
def test_bad_override_is_one_line(session: Path, bad: str, capsys: pytest.CaptureFixture[str]):
    assert main(["bench-cnn", "--session", str(session), "--set", bad]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--set" in err[0]
