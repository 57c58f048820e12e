"""Turbine description files (TOML): the known size and placement of the turbine to inspect.

Format (see ``companion/data/turbine_onshore_2mw.toml``)::

    [turbine]
    name = "onshore-2mw"
    base_ned_m = [60.0, 20.0, 0.0]     # or a [turbine.base_geodetic] table: lat_deg, lon_deg, alt_m
    tower_height_m = 78.0
    hub_overhang_m = 4.5
    hub_height_above_top_m = 2.0
    nacelle_yaw_deg = 200.0
    blade_length_m = 45.0
    rotor_phase_deg = 15.0
    rotor_tilt_deg = 5.0               # optional
    [turbine.appearance]               # optional: body sizes (the synthetic camera draws them, the graph
                                       # scales its off-axis sigmas by them)

A geodetic base is converted to local NED about the autopilot's home point, which must then be given.
"""

from __future__ import annotations

from pathlib import Path

from companion.core.frames import GeodeticPoint, geodetic_to_ned
from companion.core.skeleton import TurbineAppearance, TurbineModel
from companion.errors import ConfigError, ValidationError
from companion.io.tomlfile import Table, read_toml

#: The example turbines shipped with the package.
DATA_DIR = Path(__file__).resolve().parent.parent / "data"
EXAMPLES = {"onshore": DATA_DIR / "turbine_onshore_2mw.toml", "offshore": DATA_DIR / "turbine_offshore_8mw.toml"}


def load_turbine(path: str | Path, home: GeodeticPoint | None = None) -> TurbineModel:
    """Load ``[turbine]`` from a TOML file (or an example name: ``onshore``/``offshore``)."""
    p = EXAMPLES.get(str(path), Path(path))
    root = Table(read_toml(p), str(p))
    model = parse_turbine(root.sub("turbine", required=True), home)
    root.check_unknown()
    return model


def parse_turbine(t: Table, home: GeodeticPoint | None = None) -> TurbineModel:
    """Build a :class:`TurbineModel` from a ``[turbine]`` table; errors name the file and key."""
    if t.has("base_ned_m") and t.has("base_geodetic"):
        raise t.error("base_geodetic", "give either base_ned_m or base_geodetic, not both")
    if t.has("base_geodetic"):
        g = t.sub("base_geodetic")
        if home is None:
            raise t.error("base_geodetic", "a geodetic base needs the home position (give base_ned_m instead)")
        try:
            gp = GeodeticPoint(g.number("lat_deg"), g.number("lon_deg"), g.number("alt_m"))
        except ValidationError as exc:
            raise t.error("base_geodetic", str(exc)) from None
        g.check_unknown()
        base = tuple(float(x) for x in geodetic_to_ned(gp, home))
    else:
        base = t.vector("base_ned_m", 3, (0.0, 0.0, 0.0))
    app = t.sub("appearance")
    defaults = TurbineAppearance()
    try:
        appearance = TurbineAppearance(
            tower_base_diameter_m=app.number("tower_base_diameter_m", defaults.tower_base_diameter_m),
            tower_top_diameter_m=app.number("tower_top_diameter_m", defaults.tower_top_diameter_m),
            nacelle_length_m=app.number("nacelle_length_m", defaults.nacelle_length_m),
            nacelle_height_m=app.number("nacelle_height_m", defaults.nacelle_height_m),
            nacelle_width_m=app.number("nacelle_width_m", defaults.nacelle_width_m),
            hub_diameter_m=app.number("hub_diameter_m", defaults.hub_diameter_m),
            blade_root_chord_m=app.number("blade_root_chord_m", defaults.blade_root_chord_m),
            blade_tip_chord_m=app.number("blade_tip_chord_m", defaults.blade_tip_chord_m),
            paint_rgb=app.vector("paint_rgb", 3, defaults.paint_rgb),  # type: ignore[arg-type]
        )
    except ValidationError as exc:
        raise ConfigError(f"{t.key('appearance')}: {exc}") from None
    app.check_unknown()
    d = TurbineModel()
    kwargs = dict(
        base_ned_m=base,
        tower_height_m=t.number("tower_height_m"),
        hub_overhang_m=t.number("hub_overhang_m", d.hub_overhang_m),
        hub_height_above_top_m=t.number("hub_height_above_top_m", d.hub_height_above_top_m),
        nacelle_yaw_deg=t.number("nacelle_yaw_deg"),
        blade_length_m=t.number("blade_length_m"),
        rotor_phase_deg=t.number("rotor_phase_deg", d.rotor_phase_deg),
        rotor_tilt_deg=t.number("rotor_tilt_deg", d.rotor_tilt_deg),
        name=t.get("name", str, d.name),
        appearance=appearance,
    )
    t.check_unknown()
    try:
        return TurbineModel(**kwargs)  # type: ignore[arg-type]
    except ValidationError as exc:
        raise ConfigError(f"{t.source}: [{t.section}] {exc}") from None
