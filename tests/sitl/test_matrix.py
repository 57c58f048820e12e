"""`sitl matrix`: a tiny matrix (two flights of a few seconds, two worker processes) flies, prints its table
and writes a JSON that reads back with one row per flight and the means; bad options fail in one line."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from companion.errors import ConfigError, TurbineLocError
from sitl.cli import main as sitl_main
from sitl.matrix import MatrixOptions, geometric_mean, load_matrix, plan_jobs, summarise
from sitl.scenario import scenario_names


def test_tiny_matrix_flies_in_parallel_and_reads_back(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "m"
    rc = sitl_main(
        [
            "matrix",
            "--scenarios",
            "onshore_default",
            "--profiles",
            "benign,harsh",
            "--seeds",
            "4",
            "--duration",
            "3",
            "--workers",
            "2",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "onshore_default" in text and "harsh" in text and "mean" in text
    doc = load_matrix(out / "matrix.json")
    assert doc["workers"] == 2
    flights = doc["flights"]
    assert [(f["scenario"], f["profile"], f["seed"]) for f in flights] == [
        ("onshore_default", "benign", 4),
        ("onshore_default", "harsh", 4),
    ]
    for f in flights:
        assert "error" not in f
        assert f["telemetry_m"] > 0 and (f["estimate_m"] is None or f["estimate_m"] > 0)
        assert Path(f["report"]).is_file()
    benign, harsh = flights
    assert harsh["telemetry_m"] > benign["telemetry_m"]  # the harsh profile errs more from take-off
    means = doc["geometric_means"]
    assert set(means) == {"benign", "harsh", "all"} and means["all"]["flights"] == 2
    assert means["all"]["telemetry_m"] == pytest.approx(math.sqrt(benign["telemetry_m"] * harsh["telemetry_m"]))
    assert (out / "matrix.png").stat().st_size > 1000


def test_plan_and_summaries() -> None:
    jobs = plan_jobs(MatrixOptions(profiles=("benign", "rtk"), seeds=(1, 2), workers=2))
    assert len(jobs) == len(scenario_names()) * 2 * 2 and len({j.out_dir for j in jobs}) == len(jobs)
    sets = ("graph.telemetry_correlation_s=none", "filter.fuse_keyframes=true")
    assert {j.companion_set for j in plan_jobs(MatrixOptions(profiles=("benign",), companion_set=sets))} == {sets}
    assert geometric_mean([1.0, 4.0, None, 0.0]) == pytest.approx(2.0) and geometric_mean([None]) is None
    rows = [
        {"profile": "a", "estimate_m": 0.1, "sent_fraction": 0.0, "refused_max_s": 1.0},
        {"profile": "a", "estimate_m": 0.4, "sent_fraction": 1.0, "refused_max_s": 4.0},
        {"profile": "b", "error": "boom"},
    ]
    s = summarise(rows)
    assert s["a"]["estimate_m"] == pytest.approx(0.2) and s["a"]["sent_fraction"] == pytest.approx(0.5)
    assert s["a"]["refused_max_s"] == 4.0 and s["b"]["failed"] == 1 and s["all"]["flights"] == 3


def test_bad_options_fail_in_one_line(tmp_path: Path) -> None:
    with pytest.raises(TurbineLocError, match="unknown error profile"):
        MatrixOptions(profiles=("gentle",))
    with pytest.raises(TurbineLocError, match="--duration"):
        MatrixOptions(duration_s=-1.0)
    with pytest.raises(ConfigError, match="SECTION.KEY=VALUE"):
        MatrixOptions(companion_set=("no_section=1",))
    with pytest.raises(ConfigError, match="no such scenario"):
        plan_jobs(MatrixOptions(scenarios=("nowhere",)))
    bad = tmp_path / "x.json"
    bad.write_text("{")
    with pytest.raises(TurbineLocError, match="not a matrix JSON"):
        load_matrix(bad)
