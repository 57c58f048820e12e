"""The companion config a SITL run uses: written as a real TOML file and loaded with the app's own loader.

Both ``sitl fly`` (which starts ``companion run --config`` on it) and ``sitl fly --offline`` (which builds the
pipeline in-process from it) go through :func:`companion.io.config.load_config`, so the simulated flight
exercises exactly the configuration path a drone uses.
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Sequence
from pathlib import Path

from companion.core.skeleton import TurbineModel
from sitl.gps_imu_error import RECEIVERS, SURVEYS
from sitl.scenario import Scenario


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, str | Path):
        return json.dumps(str(v))
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} to TOML")


def _turbine_table(t: TurbineModel) -> list[str]:
    a = t.appearance
    lines = ["[turbine]", f"name = {_toml_value(t.name)}", f"base_ned_m = {_toml_value(list(t.base_ned_m))}"]
    for k in (
        "tower_height_m",
        "hub_overhang_m",
        "hub_height_above_top_m",
        "nacelle_yaw_deg",
        "blade_length_m",
        "rotor_phase_deg",
        "rotor_tilt_deg",
    ):
        lines.append(f"{k} = {_toml_value(float(getattr(t, k)))}")
    lines.append("[turbine.appearance]")
    for k in (
        "tower_base_diameter_m",
        "tower_top_diameter_m",
        "nacelle_length_m",
        "nacelle_height_m",
        "nacelle_width_m",
        "hub_diameter_m",
        "blade_root_chord_m",
        "blade_tip_chord_m",
    ):
        lines.append(f"{k} = {_toml_value(float(getattr(a, k)))}")
    lines.append(f"paint_rgb = {_toml_value(list(a.paint_rgb))}")
    return lines


#: The oracle's heatmaps are the ideal thin skeleton rendered from the ground truth: pixel-exact peaks and no
#: body off-axis offsets, so the graph weighs them as such (the defaults describe the CNN).
ORACLE_MEASUREMENT_MODEL: dict[str, object] = {
    "point_sigma_px": 1.0,
    "line_sigma_px": 1.0,
    "ambiguous_line_sigma_px": 1.0,
    "tower_axis_sigma_diameters": 0.0,
    "nacelle_axis_sigma_heights": 0.0,
    "blade_axis_sigma_chords": 0.0,
    "point_body_sigma_hub_diameters": 0.0,
}


#: ``[graph] telemetry_sigma_*`` per receiver class, as a user takes them from the hardware's specification
#: (never from the simulated error): 1 sigma per axis of the autopilot's position in the turbine's frame, and
#: of its heading.
#:
#: - ``standard``: a single-frequency GNSS (u-blox NEO-M9N: 1.5 m CEP horizontal = 1.3 m per axis, vertical
#:   about twice that) on which the local origin is set, plus the turbine's +-1-2 m survey: 2.5 m; a PX4
#:   compass heading after calibration, 2-3 deg: 3 deg.
#: - ``rtk``: an RTK receiver (u-blox ZED-F9P: 0.01 m + 1 ppm CEP) and an RTK-surveyed turbine: 0.05 m; the
#:   heading is still the compass's, 3 deg.
RECEIVER_PRIOR_SIGMAS: dict[str, dict[str, float]] = {
    "standard": {"telemetry_sigma_translation_m": 2.5, "telemetry_sigma_rotation_rad": round(math.radians(3.0), 5)},
    "rtk": {"telemetry_sigma_translation_m": 0.05, "telemetry_sigma_rotation_rad": round(math.radians(3.0), 5)},
}
assert set(RECEIVER_PRIOR_SIGMAS) == set(RECEIVERS)


#: ``[graph] nacelle_yaw_sigma_deg`` per survey class (``[errors] survey``), as a user knows how the turbine
#: description was made: ``exact``, the description is the turbine (the ``benign`` world): "none"; ``standard``,
#: the nacelle's yaw from SCADA or a survey, which turns with the wind: 3 deg (the companion's default).
SURVEY_NACELLE_YAW_SIGMA: dict[str, object] = {"exact": "none", "standard": 3.0}
assert set(SURVEY_NACELLE_YAW_SIGMA) == set(SURVEYS)


#: ``[smoother] tau_s`` per receiver class (None: the companion's default, 5 s): the complementary filter's
#: crossover, where the position's white noise and the integrated velocity's noise are equal (tau ~ sigma_p /
#: sigma_v). A standard receiver's 0.5 m epoch noise against 0.05 m/s: the default. RTK (u-blox ZED-F9P: 0.01 m
#: + 1 ppm CEP, velocity 0.05 m/s) 0.2 s: a 5 s crossover integrates the velocity's noise into an RTK position
#: that has none to remove (``rtk`` hard_drift: the smoothed telemetry 0.030 m against the autopilot's 0.018 m,
#: and the estimate, which passes the telemetry's position through, with it).
RECEIVER_SMOOTHER_TAU_S: dict[str, float | None] = {"standard": None, "rtk": 0.2}
assert set(RECEIVER_SMOOTHER_TAU_S) == set(RECEIVERS)


def telemetry_prior_sigmas(receiver: str) -> dict[str, float]:
    """The graph's per-keyframe GPS/IMU prior (``[graph] telemetry_sigma_*``) for a receiver class.

    From the receiver's specification only (:data:`RECEIVER_PRIOR_SIGMAS`), as a user would set it: the
    simulated error's true size never reaches the companion (the ``harsh`` profile is about twice worse).
    """
    if receiver not in RECEIVER_PRIOR_SIGMAS:
        raise ValueError(f"unknown receiver class {receiver!r} (one of {', '.join(RECEIVER_PRIOR_SIGMAS)})")
    return dict(RECEIVER_PRIOR_SIGMAS[receiver])


def companion_config_text(
    scenario: Scenario,
    *,
    mavlink_url: str,
    camera_url: str,
    perception_mode: str = "cnn",
    model: Path | None = None,
    log_path: Path | None = None,
    extra: dict[str, dict[str, object]] | None = None,
) -> str:
    """TOML text of the companion config for ``scenario`` (``extra``: section -> key -> value overrides)."""
    cam = scenario.camera.intrinsics
    m = scenario.camera.mount
    sections: dict[str, dict[str, object]] = {
        "connection": {"url": mavlink_url, "connect_timeout_s": 20.0, "latency_usec": 0},
        "camera": {
            "width_px": cam.width_px,
            "height_px": cam.height_px,
            "fx_px": cam.fx_px,
            "fy_px": cam.fy_px,
            "cx_px": cam.cx_px,
            "cy_px": cam.cy_px,
            "dist": list(cam.dist),
        },
        "camera.stream": {"source": "sitl", "device": camera_url, "latency_usec": 0},
        "camera.mount": {
            "offset_frd_m": list(m.offset_frd_m),
            "pitch_deg": m.pitch_deg,
            "yaw_deg": m.yaw_deg,
            "roll_deg": m.roll_deg,
        },
        "perception": {"mode": perception_mode},
        "log": {"enabled": log_path is not None},
        "graph": {
            **telemetry_prior_sigmas(scenario.errors.receiver),
            "nacelle_yaw_sigma_deg": SURVEY_NACELLE_YAW_SIGMA[scenario.errors.survey],
        },
    }
    tau = RECEIVER_SMOOTHER_TAU_S[scenario.errors.receiver]
    if tau is not None:
        sections["smoother"] = {"tau_s": tau}
    if perception_mode == "oracle":
        sections["graph"].update(ORACLE_MEASUREMENT_MODEL)
        # error-free heatmaps place every point exactly: search all four classes, as the paper does
        sections["search"] = {"point_classes": ["base", "top", "hub", "tip"]}
    if model is not None:
        sections["perception"]["model"] = str(model)
    if log_path is not None:
        sections["log"]["path"] = str(log_path)
    for sec, kv in (extra or {}).items():
        sections.setdefault(sec, {}).update(kv)
    lines = [f"# generated by sitl for scenario {scenario.name!r}", ""]
    for sec, kv in sections.items():
        lines.append(f"[{sec}]")
        lines.extend(f"{k} = {_toml_value(v)}" for k, v in kv.items())
        lines.append("")
    lines.extend(_turbine_table(scenario.surveyed_turbine()))  # as surveyed; the renderer has the true one
    return "\n".join(lines) + "\n"


def parse_companion_set(items: Sequence[str]) -> dict[str, dict[str, object]]:
    """``--companion-set SECTION.KEY=VALUE`` overrides as ``extra`` for :func:`companion_config_text`.

    VALUE is a TOML value (``1.0``, ``true``, ``"none"``, ``[1, 2]``); a bare word that is not one is taken as a
    string (``none``, ``huber``). SECTION may itself be dotted (``camera.stream.latency_usec=0``). The app's own
    loader validates the key and value when the config is read.
    """
    from companion.errors import ConfigError

    out: dict[str, dict[str, object]] = {}
    for item in items:
        name, eq, raw = item.partition("=")
        section, dot, key = name.strip().rpartition(".")
        if not eq or not dot or not section or not key:
            raise ConfigError(
                f"--companion-set {item!r}: expected SECTION.KEY=VALUE (e.g. graph.prior_sigma_translation_m=1)"
            )
        raw = raw.strip()
        try:
            value: object = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw
        out.setdefault(section, {})[key] = value
    return out


def write_companion_config(path: Path, scenario: Scenario, **kwargs: object) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(companion_config_text(scenario, **kwargs))  # type: ignore[arg-type]
    return path
