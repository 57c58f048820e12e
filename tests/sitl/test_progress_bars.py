"""The long sitl commands draw a progress bar on a terminal and none with ``--no-progress`` (issue 24)."""

from __future__ import annotations

import io
import json
import sys
from pathlib import Path

import pytest

from sitl import cli
from sitl.scenario import load_scenario
from sitl.sim_camera import frame_times_usec, prerender

SCENARIO = Path(__file__).resolve().parents[1] / "fixtures" / "scenario_ci.toml"


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.mark.parametrize("no_progress", [False, True])
def test_synth_data_bar_and_no_progress(
    no_progress: bool, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    err = _Tty()
    monkeypatch.setattr(sys, "stderr", err)
    argv = ["synth-data", "--out", str(tmp_path), "--n", "2", "--width", "32", "--height", "24"]
    assert cli.main(argv + (["--no-progress"] if no_progress else [])) == 0
    assert "2 images in" in capsys.readouterr().out
    assert len(json.loads((tmp_path / "annotations.json").read_text())["images"]) == 2  # every image, either way
    assert ("synth-data" in err.getvalue()) is not no_progress


def test_prerender_bar_only_on_a_terminal(monkeypatch: pytest.MonkeyPatch) -> None:
    scenario = load_scenario(str(SCENARIO))
    times = frame_times_usec(scenario.camera.fps, 200_000)
    err = _Tty()
    monkeypatch.setattr(sys, "stderr", err)
    frames = prerender(scenario, 200_000, workers=1)
    assert [f.t_usec for f in frames] == times
    assert "camera pre-render" in err.getvalue() and f"/{len(times)} " in err.getvalue()
    pipe = io.StringIO()  # sitl fly's stderr redirected to a file: no bar
    monkeypatch.setattr(sys, "stderr", pipe)
    assert [f.t_usec for f in prerender(scenario, 200_000, workers=1)] == times
    assert pipe.getvalue() == ""


@pytest.mark.parametrize("no_progress", [False, True])
def test_offline_fly_bar_and_no_progress(
    no_progress: bool, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    err = _Tty()
    monkeypatch.setattr(sys, "stderr", err)
    argv = ["fly", "--offline", "--scenario", str(SCENARIO), "--duration", "0.4", "--perception", "oracle"]
    argv += ["--no-record", "--json", "--out", str(tmp_path)]
    assert cli.main(argv + (["--no-progress"] if no_progress else [])) == 0
    frames = json.loads((tmp_path / "report.json").read_text())["frames"]
    assert frames > 0 and '"frames"' in capsys.readouterr().out  # the same flight either way
    assert ("fly (offline)" in err.getvalue() and f"/{frames} " in err.getvalue()) is not no_progress
