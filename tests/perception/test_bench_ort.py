"""`python -m companion.tools.bench_ort`: ONNX Runtime session options A/B on the shipped CNN, in one process.
Timings are reported, not asserted; what is asserted is what the A/B rests on (the same graph and input for every
variant, the app's own session as the baseline, every variant timed as often)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from companion.tools import bench_ort


def test_variants_run_the_same_graph_and_report_ratios(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "ort.json"
    assert bench_ort.main(["--variants", "same", "threads1", "basic", "--runs", "3", "--warmup", "1",
                           "--out", str(out)]) == 0
    r = json.loads(out.read_text())
    v = r["variants"]
    assert list(v) == ["app", "same", "threads1", "basic"]  # the app's session first: the baseline
    assert v["app"]["wall_over_app"] == {"p50": 1.0, "p99": 1.0}
    # the app's options in a session of its own and one intra-op thread compute exactly what the app does;
    # another graph optimisation level fuses differently (float rounding), but it is the same network
    assert v["same"]["max_abs_diff_vs_app"] == 0.0 and v["threads1"]["max_abs_diff_vs_app"] == 0.0
    assert v["basic"]["max_abs_diff_vs_app"] < 1e-4
    assert v["threads1"]["options"]["intra_op_threads"] == 1
    assert all(x["cpu_ms"]["p50"] > 0 and x["wall_ms"]["p50"] > 0 for x in v.values())
    assert "threads1" in capsys.readouterr().out


def test_an_unknown_variant_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        bench_ort.main(["--variants", "nonsense"])
    assert "nonsense" in capsys.readouterr().err
