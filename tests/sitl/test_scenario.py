"""Scenario files: the packaged scenarios load and meet their purpose; bad files fail with one clear line."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from companion.core.heatmaps import project_skeleton
from companion.errors import ConfigError
from sitl.scenario import SCENARIO_DIR, GapMode, load_scenario, scenario_names

DEFAULT = (SCENARIO_DIR / "onshore_default.toml").read_text()


def test_packaged_scenarios() -> None:
    assert {"onshore_default", "offshore_large", "hard_drift", "onshore_4mw_partial"} <= set(scenario_names())
    on, off, hard = (load_scenario(n) for n in ("onshore_default", "offshore_large", "hard_drift"))
    assert on.turbine.tower_height_m + on.turbine.hub_height_above_top_m == pytest.approx(80.0)
    assert on.turbine.blade_length_m == 45.0
    assert on.duration_usec == 90_000_000 and on.errors.drift_reach_s == pytest.approx(90.0)
    assert 105.0 <= off.turbine.tower_height_m + off.turbine.hub_height_above_top_m <= 115.0
    assert off.turbine.blade_length_m == 80.0
    assert hard.errors.position_drift_m > on.errors.position_drift_m
    assert hard.errors.heading_drift_deg > on.errors.heading_drift_deg
    assert {g.mode for g in hard.view_gaps} == {GapMode.YAW_AWAY, GapMode.BLANK}
    assert on.camera.mount.pitch_deg == 15.0 and on.camera.fps == 15.0
    assert on.goals.estimate_translation_rmse_m == 0.3 and on.goals.min_improvement_factor == 5.0
    # a name, a relative path and an absolute path give the same scenario
    same = load_scenario(SCENARIO_DIR / "onshore_default.toml")
    assert same.turbine == on.turbine and same.errors == on.errors


def test_4mw_partial_scenario_is_a_new_geometry_and_plan_that_sees_the_turbine() -> None:
    sc = load_scenario("onshore_4mw_partial")
    others = [load_scenario(n) for n in ("onshore_default", "offshore_large", "hard_drift")]
    hub = sc.turbine.tower_height_m + sc.turbine.hub_height_above_top_m
    assert 120.0 <= hub <= 130.0 and sc.turbine.blade_length_m == 72.0 and sc.plan_options.blades == (1, 2)
    for o in others:  # a geometry, parking and plan no other scenario has
        assert sc.turbine.blade_length_m != o.turbine.blade_length_m
        assert sc.turbine.rotor_phase_deg != o.turbine.rotor_phase_deg
        assert sc.plan_options.standoff_m != o.plan_options.standoff_m
    traj, sk = sc.trajectory(), sc.turbine.skeleton()
    ts = np.arange(0, traj.duration_usec, 500_000)
    views = [project_skeleton(sc.camera.intrinsics, traj.camera_pose_at(int(t)), sk) for t in ts]
    n = np.array([sum(x is not None for x in v.lines_uv_px) for v in views])
    assert np.mean(n >= 2) >= 0.85 and np.mean(n >= 1) >= 0.98


def test_hard_scenario_loses_the_turbine_in_its_gaps() -> None:
    sc = load_scenario("hard_drift")
    traj, sk = sc.trajectory(), sc.turbine.skeleton()
    for g in sc.view_gaps:
        mid = int((g.start_s + g.end_s) / 2 * 1e6)
        seen = project_skeleton(sc.camera.intrinsics, traj.camera_pose_at(mid), sk).visible_fraction() > 0
        if g.mode is GapMode.YAW_AWAY:
            assert not seen
        else:
            assert seen and sc.camera_blank_at(mid)
        assert sc.in_view_gap(mid) and not sc.in_view_gap(int((g.start_s - 5) * 1e6))


def test_default_scenario_sees_the_turbine() -> None:
    sc = load_scenario("onshore_default")
    traj, sk = sc.trajectory(), sc.turbine.skeleton()
    ts = np.arange(0, traj.duration_usec, 250_000)
    cam = sc.camera.intrinsics
    views = [project_skeleton(cam, traj.camera_pose_at(int(t)), sk) for t in ts]
    n = np.array([sum(x is not None for x in v.lines_uv_px) for v in views])
    assert np.mean(n >= 2) >= 0.9


def test_turbine_from_a_file(tmp_path: Path) -> None:
    start = DEFAULT.index("[turbine]")
    end = DEFAULT.index("[plan]")
    text = DEFAULT[:start] + DEFAULT[end:]
    text = text.replace("seed = 1\n", 'seed = 1\nturbine_file = "onshore"\n')
    p = tmp_path / "from_file.toml"
    p.write_text(text)
    sc = load_scenario(p)
    assert sc.turbine.name == "onshore-2mw" and sc.turbine.rotor_phase_deg == 15.0
    (tmp_path / "t.toml").write_text(DEFAULT[start:end])
    p.write_text(text.replace('turbine_file = "onshore"', 'turbine_file = "t.toml"'))
    assert load_scenario(p).turbine.rotor_phase_deg == 60.0  # relative to the scenario file


@pytest.mark.parametrize(
    ("old", "new", "match"),
    [
        ("standoff_m = 15.0", "standoff_m = 1.0", r"\[plan\].*standoff_m"),
        ("standoff_m = 15.0", "standof_m = 15.0", r"plan\.standof_m: unknown key"),
        ("gps_noise_m = 0.4", 'gps_noise_m = "x"', r"errors\.benign\.gps_noise_m"),
        ('profile = "benign"', 'profile = "gentle"', r"errors\.profile: must be one of"),
        ('profile = "benign"', 'profile = "benign"\nwander_h_m = -1.0', r"\[errors\].*wander_h_m"),
        ('profile = "benign"', 'profile = "benign"\nreceiver = "dgps"', r"\[errors\].*receiver"),
        (
            "\n[errors.benign]\n",
            "\n[errors.harsh]\nstep_rate_per_min = -1\n[errors.benign]\n",
            r"errors\.harsh.*step_rate",
        ),
        ("blade_length_m = 45.0", "blade_length_m = 90.0", r"\[turbine\].*blade_length_m"),
        ("duration_s = 90.0", "duration_s = 1.0", r"duration_s"),
        ("fps = 15.0", "fps = 0.0", r"camera\.fps"),
        ("pitch_deg = 15.0", "pitch_deg = 120.0", r"camera\.mount"),
        ("[goals]", "[goals]\nfoo = 1", r"goals\.foo: unknown key"),
        ("[scenario]", "[scenario]\nturbine_file = 'onshore'", r"turbine_file"),
        ("[errors]", "[errors]\ndrift_reach_s = 0.0", r"\[errors\].*drift_reach_s"),
    ],
)
def test_bad_values_name_file_and_key(tmp_path: Path, old: str, new: str, match: str) -> None:
    assert old in DEFAULT
    p = tmp_path / "bad.toml"
    p.write_text(DEFAULT.replace(old, new, 1))
    with pytest.raises(ConfigError, match=match) as info:
        load_scenario(p)
    msg = str(info.value)
    assert "\n" not in msg and str(p) in msg


def test_bad_view_gaps(tmp_path: Path) -> None:
    p = tmp_path / "gaps.toml"
    two = "\n[[view_gaps]]\nstart_s = 10.0\nend_s = 20.0\n[[view_gaps]]\nstart_s = 15.0\nend_s = 25.0\n"
    p.write_text(DEFAULT + two)
    with pytest.raises(ConfigError, match="overlap"):
        load_scenario(p)
    p.write_text(DEFAULT + "\n[[view_gaps]]\nstart_s = 85.0\nend_s = 95.0\n")
    with pytest.raises(ConfigError, match="after the flight"):
        load_scenario(p)
    p.write_text(DEFAULT + '\n[[view_gaps]]\nstart_s = 10.0\nend_s = 20.0\nmode = "sideways"\n')
    with pytest.raises(ConfigError, match=r"view_gaps\[0\]\.mode"):
        load_scenario(p)


def test_error_profiles_select_and_override(tmp_path: Path) -> None:
    from sitl.gps_imu_error import PROFILES, profile_config

    benign = load_scenario("onshore_default")
    assert benign.error_profile == "benign" and benign.errors.wander_h_m == 0.0
    for name in PROFILES:
        sc = load_scenario("hard_drift", errors=name)
        assert sc.error_profile == name
        if name != "benign":  # the file's [errors.benign] keys apply to benign only
            assert sc.errors == profile_config(name, drift_reach_s=120.0)
    assert load_scenario("hard_drift").errors.position_drift_m == 6.0
    # keys directly under [errors] apply to any profile; [errors.PROFILE] to that profile
    text = DEFAULT.replace('profile = "benign"', 'profile = "realistic"\nwander_tau_s = 30.0', 1)
    text += "\n[errors.realistic]\nstep_max_m = 1.0\n"
    p = tmp_path / "s.toml"
    p.write_text(text)
    sc = load_scenario(p)
    assert sc.errors.wander_tau_s == 30.0 and sc.errors.step_max_m == 1.0 and sc.errors.origin_offset_h_m > 0
    assert load_scenario(p, errors="harsh").errors.step_max_m == PROFILES["harsh"]["step_max_m"]
    with pytest.raises(ConfigError, match="--errors must be one of"):
        load_scenario(p, errors="nope")


def test_missing_files_and_names() -> None:
    with pytest.raises(ConfigError, match="no such scenario"):
        load_scenario("no_such_scenario")
    with pytest.raises(ConfigError, match="not found"):
        load_scenario("/nonexistent/x.toml")


def test_scoring_truth_is_the_flight_seen_from_the_surveyed_tower() -> None:
    benign = load_scenario("onshore_default")
    assert benign.scoring_trajectory() is benign.trajectory()  # no survey error: the true flight itself
    sc = load_scenario("onshore_default", errors="harsh")
    true_sk, surveyed_sk = sc.turbine.skeleton(), sc.surveyed_turbine().skeleton()
    assert np.abs(surveyed_sk.points_ned_m - true_sk.points_ned_m).max() > 0.5
    assert sc.surveyed_turbine().nacelle_yaw_deg != sc.turbine.nacelle_yaw_deg
    mapped = sc.scoring_trajectory()
    for t in (20_000_000, 45_000_000, 70_000_000):
        T_true, T_map = sc.trajectory().pose_at(t), mapped.pose_at(t)
        # the tower (base and top) is where it was, seen from the body; the attitude is the true one
        rel_true = (true_sk.points_ned_m[:2] - T_true.t) @ T_true.R
        rel_map = (surveyed_sk.points_ned_m[:2] - T_map.t) @ T_map.R
        np.testing.assert_allclose(rel_map, rel_true, atol=1e-6)
        np.testing.assert_allclose(T_map.R, T_true.R, atol=1e-12)
    # the map itself with a yaw: the whole turbine's geometry is kept relative to the body
    from sitl.scenario import TurbineFrameTrajectory

    yawed = TurbineFrameTrajectory(sc.trajectory(), np.asarray(true_sk.points_ned_m[0]), np.zeros(3), np.radians(3.0))
    T_true, T_y = sc.trajectory().pose_at(45_000_000), yawed.pose_at(45_000_000)
    c, s3 = np.cos(np.radians(3.0)), np.sin(np.radians(3.0))
    Rz = np.array([[c, -s3, 0.0], [s3, c, 0.0], [0.0, 0.0, 1.0]])
    moved = (true_sk.points_ned_m - true_sk.points_ned_m[0]) @ Rz.T + true_sk.points_ned_m[0]
    np.testing.assert_allclose((moved - T_y.t) @ T_y.R, (true_sk.points_ned_m - T_true.t) @ T_true.R, atol=1e-6)
