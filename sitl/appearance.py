"""Scene appearance for the synthetic camera: sky, clouds, sea/land, sun, paint and camera effects.

A :class:`SceneAppearance` is a frozen record of everything about a synthetic image that is not
geometry: the sky gradient and procedural clouds, a sea or land surface (colours and texture), the
sun direction, turbine paint (white / light-grey variations, optional red tip bands, a yellow
transition piece offshore), exposure, defocus and motion blur, sensor noise and JPEG artefacts.
:func:`sample_appearance` draws one from an ``np.random.Generator`` (deterministic for a seed);
:func:`apply_camera_effects` turns the renderer's float image into the final uint8 image.

Colours are RGB tuples in 0..1 (display values). Procedural textures come from a small bank of
periodic 1/f noise tiles (:func:`noise_tile`), built once per process from fixed seeds.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import Enum
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.errors import ValidationError, require_finite

RGB = tuple[float, float, float]

#: Number of procedural noise tiles in the bank and their size (pixels, square, periodic).
N_TILES = 8
TILE_SIZE = 256

#: Material palette indices used by the renderer (see :func:`material_palette`).
MAT_PAINT = 0
MAT_NACELLE = 1
MAT_TIP_BAND = 2
MAT_BASE_BAND = 3
MAT_DOOR = 4
MAT_LOGO = 5
N_MATERIALS = 6


class NacelleShape(Enum):
    """Nacelle housings seen on modern turbines (:class:`TurbineStyle`)."""

    BOX = "box"  # most European and Chinese 2-15 MW machines (Vestas, Siemens Gamesa, Nordex, GE)
    ROUND = "round"  # a cylinder with a rounded rear (GE 1.5 MW, older Vestas, many offshore designs)
    EGG = "egg"  # an ellipsoid housing (Enercon)


@dataclass(frozen=True)
class TurbineStyle:
    """Detailed turbine geometry and wear for the renderer (``SceneAppearance.style``; None: the classic look).

    Blade (planform from the NREL 5-MW, DTU 10-MW and IEA 15-MW reference turbines: Jonkman et al. 2009,
    NREL/TP-500-38060; Bak et al. 2013, DTU Wind Energy Report-I-0092; Gaertner et al. 2020, NREL/TP-5000-75698):
    a root cylinder of ``root_diameter_frac`` times the largest chord (0.76, 0.87, 0.90 in those three) over the
    first 4 % of the span, widening to the largest chord (the turbine's ``blade_root_chord_m``) at
    ``max_chord_span`` (about 0.2-0.27 of the span), then tapering to ``blade_tip_chord_m``. The chord is turned
    out of the rotor plane by the pitch plus a twist of ``twist_deg`` inboard (13.3, 14.5, 15.6 deg), falling to
    about 0 at the tip. Sections are ellipses of 100 % (root) to 18 % (tip) thickness, not airfoil profiles; the
    blade rotates about its pitch axis, which lies at 50 % of the chord at the root cylinder and at
    ``pitch_axis_frac`` of the chord from the leading edge outboard of the largest chord (about 0.25-0.35 in the
    reference designs), so a face-on blade's silhouette is wider on its trailing-edge side of the axis.

    Wear: ``erosion`` darkens the leading edge over the outer 35 % of the span (rain erosion, worst at the tip);
    ``soiling`` adds streaky dirt to the paint (0: clean, 1: heavily soiled). ``flanges``: bolted tower section
    joints (towers are 3-5 sections of 20-30 m); ``door``: the tower door at the base, facing ``door_azimuth_deg``.
    ``shadows``: the turbine's cast shadows on itself and on the ground. ``logo``: a logo panel on a box nacelle's
    sides.
    """

    nacelle: NacelleShape = NacelleShape.BOX
    cone_spinner: bool = False
    root_diameter_frac: float = 0.8
    max_chord_span: float = 0.22
    twist_deg: float = 13.0
    pitch_axis_frac: float = 0.3
    erosion: float = 0.0
    soiling: float = 0.0
    flanges: int = 3
    door: bool = True
    door_azimuth_deg: float = 0.0
    #: Cast shadows of the turbine on itself (blades on the tower and nacelle; :mod:`sitl.render_shadows`).
    shadows: bool = True
    #: A maker's logo panel on each side of a box nacelle, in ``logo_rgb``.
    logo: bool = False
    logo_rgb: tuple[float, float, float] = (0.05, 0.25, 0.55)

    def __post_init__(self) -> None:
        require_finite(
            "turbine style",
            [self.root_diameter_frac, self.max_chord_span, self.twist_deg, self.pitch_axis_frac, self.erosion,
             self.soiling, self.door_azimuth_deg],
        )
        checks = [
            ("root_diameter_frac", self.root_diameter_frac, 0.3, 1.0),
            ("max_chord_span", self.max_chord_span, 0.1, 0.33),
            ("twist_deg", self.twist_deg, -5.0, 30.0),
            ("pitch_axis_frac", self.pitch_axis_frac, 0.2, 0.5),
            ("erosion", self.erosion, 0.0, 1.0),
            ("soiling", self.soiling, 0.0, 1.0),
        ]
        for name, v, lo, hi in checks:
            if not lo <= v <= hi:
                raise ValidationError(f"turbine style {name} must be within [{lo}, {hi}], got {v}")
        require_finite("turbine style logo_rgb", self.logo_rgb)
        if len(self.logo_rgb) != 3 or not all(0.0 <= v <= 1.0 for v in self.logo_rgb):
            raise ValidationError(f"turbine style logo_rgb must be 3 values within 0..1, got {self.logo_rgb}")
        if not 0 <= self.flanges <= 8:
            raise ValidationError(f"turbine style flanges must be within [0, 8], got {self.flanges}")


def sample_style(rng: np.random.Generator) -> TurbineStyle:
    """A random :class:`TurbineStyle` within the documented ranges (see its docstring for the sources).

    Nacelle box 60 %, round 25 %, egg 15 %; cone spinner 40 %; root cylinder 0.7-0.92 of the largest chord at
    0.18-0.28 of the span; twist 10-16 deg; pitch axis 0.25-0.38 of the chord; erosion 0 (40 %) or up to 1;
    soiling 0-0.8; 2-4 flanges; a door on 85 % of towers, facing anywhere; a logo on 60 % of nacelles (dark blue,
    teal, green, red or dark grey).
    """
    nac = [NacelleShape.BOX, NacelleShape.ROUND, NacelleShape.EGG][int(rng.choice(3, p=[0.6, 0.25, 0.15]))]
    return TurbineStyle(
        nacelle=nac,
        cone_spinner=bool(rng.random() < 0.4),
        root_diameter_frac=float(rng.uniform(0.7, 0.92)),
        max_chord_span=float(rng.uniform(0.18, 0.28)),
        twist_deg=float(rng.uniform(10.0, 16.0)),
        pitch_axis_frac=float(rng.uniform(0.25, 0.38)),
        erosion=0.0 if rng.random() < 0.4 else float(rng.uniform(0.0, 1.0)),
        soiling=float(rng.uniform(0.0, 0.8)),
        flanges=int(rng.integers(2, 5)),
        door=bool(rng.random() < 0.85),
        door_azimuth_deg=float(rng.uniform(0.0, 360.0)),
        logo=bool(rng.random() < 0.6),
        logo_rgb=_LOGO_COLOURS[int(rng.integers(len(_LOGO_COLOURS)))],
    )


#: Logo colours seen on nacelles (dark blue, teal, green, red, dark grey).
_LOGO_COLOURS: tuple[tuple[float, float, float], ...] = (
    (0.05, 0.25, 0.55), (0.0, 0.5, 0.55), (0.15, 0.5, 0.25), (0.65, 0.1, 0.1), (0.2, 0.2, 0.22),
)


class SurfaceKind(Enum):
    """What the ground plane at the turbine base looks like."""

    SEA = "sea"
    LAND = "land"


@dataclass(frozen=True)
class SceneAppearance:
    """Everything about a synthetic image besides geometry (see module docstring for units)."""

    surface: SurfaceKind = SurfaceKind.LAND
    # ---- sky ---------------------------------------------------------------------------------
    sky_zenith_rgb: RGB = (0.32, 0.52, 0.85)
    sky_horizon_rgb: RGB = (0.74, 0.82, 0.92)
    cloud_cover: float = 0.3  # 0 clear .. 1 overcast
    cloud_rgb: RGB = (0.96, 0.96, 0.97)
    cloud_shadow: float = 0.25  # darkening of thick cloud parts, 0..1
    cloud_tile: int = 0
    cloud_period_m: float = 2500.0  # one noise tile spans this many metres on the cloud layer
    cloud_height_m: float = 1500.0  # cloud layer height above the camera
    cloud_offset: tuple[float, float] = (0.0, 0.0)  # tile fractions
    # ---- ground / sea --------------------------------------------------------------------------
    ground_rgb_a: RGB = (0.27, 0.36, 0.17)
    ground_rgb_b: RGB = (0.45, 0.42, 0.28)
    ground_tile: int = 1
    ground_period_m: float = 400.0
    ground_contrast: float = 0.8
    ground_offset: tuple[float, float] = (0.0, 0.0)
    ground_angle_deg: float = 0.0  # texture rotation (wind direction for waves)
    ground_stretch: float = 1.0  # anisotropy of the texture (waves are long across the wind)
    glint: float = 0.0  # sun glint strength on water
    haze_rgb: RGB = (0.78, 0.83, 0.90)
    visibility_m: float = 4000.0  # distance where haze reaches 63 %
    horizon_relief_deg: float = 0.0  # distant hills over the horizon, up to this high (0: a flat horizon)
    horizon_haze: float = 0.6  # their haze, 0 (ground colour) .. 1 (haze colour)
    # ---- light ---------------------------------------------------------------------------------
    sun_azimuth_deg: float = 135.0
    sun_elevation_deg: float = 40.0
    sun_strength: float = 0.75
    ambient: float = 0.45
    specular: float = 0.12
    # ---- turbine paint ---------------------------------------------------------------------------
    paint_rgb: RGB | None = None  # None: the turbine's own TurbineAppearance.paint_rgb
    nacelle_shade: float = 1.0  # nacelle albedo relative to paint
    tip_bands: bool = False  # red aviation bands near the blade tips
    tip_band_rgb: RGB = (0.72, 0.12, 0.10)
    base_band: bool = False  # yellow transition piece at the tower base (offshore)
    base_band_rgb: RGB = (0.90, 0.72, 0.08)
    blade_pitch_deg: float = 4.0
    door_rgb: RGB = (0.35, 0.36, 0.37)
    #: Detailed geometry and wear (None: the classic primitives: box nacelle, three-cone blades).
    style: TurbineStyle | None = None
    # ---- camera ----------------------------------------------------------------------------------
    exposure: float = 1.0
    defocus_sigma_px: float = 0.0
    motion_blur_px: float = 0.0
    motion_blur_angle_deg: float = 0.0
    noise_sigma: float = 0.008  # Gaussian sensor noise, fraction of full scale
    auto_exposure: bool = False  # scale the exposure to a mean luminance of 0.55 (times ``exposure``)
    jpeg_quality: int | None = None  # None: no JPEG round trip
    seed: int = 0  # noise realisation

    def __post_init__(self) -> None:
        rgbs = [self.sky_zenith_rgb, self.sky_horizon_rgb, self.cloud_rgb, self.ground_rgb_a, self.ground_rgb_b]
        rgbs += [self.haze_rgb, self.tip_band_rgb, self.base_band_rgb, self.door_rgb]
        if self.paint_rgb is not None:
            rgbs.append(self.paint_rgb)
        for c in rgbs:
            require_finite("appearance colour", c)
            if len(c) != 3 or not all(0.0 <= v <= 1.0 for v in c):
                raise ValidationError(f"appearance colours must be 3 values within 0..1, got {c}")
        scalars = [
            self.cloud_cover,
            self.cloud_shadow,
            self.cloud_period_m,
            self.cloud_height_m,
            self.ground_period_m,
            self.ground_contrast,
            self.ground_angle_deg,
            self.ground_stretch,
            self.glint,
            self.visibility_m,
            self.horizon_relief_deg,
            self.horizon_haze,
            self.sun_azimuth_deg,
            self.sun_elevation_deg,
            self.sun_strength,
            self.ambient,
            self.specular,
            self.nacelle_shade,
            self.blade_pitch_deg,
            self.exposure,
            self.defocus_sigma_px,
            self.motion_blur_px,
            self.motion_blur_angle_deg,
            self.noise_sigma,
            *self.cloud_offset,
            *self.ground_offset,
        ]
        require_finite("appearance parameters", scalars)
        checks = [
            ("cloud_cover", self.cloud_cover, 0.0, 1.0),
            ("cloud_shadow", self.cloud_shadow, 0.0, 1.0),
            ("cloud_period_m", self.cloud_period_m, 1.0, 1e6),
            ("cloud_height_m", self.cloud_height_m, 10.0, 1e5),
            ("ground_period_m", self.ground_period_m, 0.5, 1e5),
            ("ground_contrast", self.ground_contrast, 0.0, 2.0),
            ("ground_stretch", self.ground_stretch, 0.1, 10.0),
            ("glint", self.glint, 0.0, 5.0),
            ("visibility_m", self.visibility_m, 10.0, 1e6),
            ("horizon_relief_deg", self.horizon_relief_deg, 0.0, 10.0),
            ("horizon_haze", self.horizon_haze, 0.0, 1.0),
            ("sun_elevation_deg", self.sun_elevation_deg, -10.0, 90.0),
            ("sun_strength", self.sun_strength, 0.0, 3.0),
            ("ambient", self.ambient, 0.0, 3.0),
            ("specular", self.specular, 0.0, 2.0),
            ("nacelle_shade", self.nacelle_shade, 0.0, 1.5),
            ("blade_pitch_deg", self.blade_pitch_deg, -30.0, 90.0),
            ("exposure", self.exposure, 0.05, 20.0),
            ("defocus_sigma_px", self.defocus_sigma_px, 0.0, 20.0),
            ("motion_blur_px", self.motion_blur_px, 0.0, 50.0),
            ("noise_sigma", self.noise_sigma, 0.0, 0.5),
        ]
        for name, v, lo, hi in checks:
            if not lo <= v <= hi:
                raise ValidationError(f"appearance {name} must be within [{lo}, {hi}], got {v}")
        for name, tile in (("cloud_tile", self.cloud_tile), ("ground_tile", self.ground_tile)):
            if not 0 <= tile < N_TILES:
                raise ValidationError(f"appearance {name} must be within [0, {N_TILES - 1}], got {tile}")
        if self.jpeg_quality is not None and not 1 <= self.jpeg_quality <= 100:
            raise ValidationError(f"appearance jpeg_quality must be within [1, 100], got {self.jpeg_quality}")

    # ---- derived -----------------------------------------------------------------------------------
    @property
    def sun_dir_ned(self) -> NDArray[np.float64]:
        """Unit vector from the scene towards the sun (world NED)."""
        az, el = np.radians(self.sun_azimuth_deg), np.radians(self.sun_elevation_deg)
        return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), -np.sin(el)])

    def material_palette(self, turbine_paint_rgb: RGB) -> NDArray[np.float32]:
        """Albedo (N_MATERIALS, 3) indexed by the renderer's material ids."""
        paint = np.asarray(self.paint_rgb if self.paint_rgb is not None else turbine_paint_rgb, dtype=np.float32)
        pal = np.empty((N_MATERIALS, 3), dtype=np.float32)
        pal[MAT_PAINT] = paint
        pal[MAT_NACELLE] = np.clip(paint * self.nacelle_shade, 0.0, 1.0)
        pal[MAT_TIP_BAND] = self.tip_band_rgb
        pal[MAT_BASE_BAND] = self.base_band_rgb
        pal[MAT_DOOR] = self.door_rgb
        pal[MAT_LOGO] = self.style.logo_rgb if self.style is not None else self.door_rgb
        return pal


def default_appearance(surface: SurfaceKind = SurfaceKind.LAND) -> SceneAppearance:
    """A plain, clear day with a little noise (used by tests and as a neutral reference)."""
    if surface is SurfaceKind.SEA:
        return SceneAppearance(
            surface=surface,
            ground_rgb_a=(0.06, 0.17, 0.25),
            ground_rgb_b=(0.12, 0.26, 0.33),
            ground_period_m=60.0,
            ground_stretch=3.0,
            ground_contrast=0.6,
            glint=0.8,
            base_band=True,
        )
    return SceneAppearance(surface=surface)


def _jitter(rng: np.random.Generator, rgb: RGB | NDArray[np.float64], amount: float) -> RGB:
    v = np.clip(np.asarray(rgb, dtype=np.float64) * (1.0 + rng.uniform(-amount, amount, 3)), 0.0, 1.0)
    return (float(v[0]), float(v[1]), float(v[2]))


def _lerp(a: RGB, b: RGB, f: float) -> RGB:
    return (a[0] + (b[0] - a[0]) * f, a[1] + (b[1] - a[1]) * f, a[2] + (b[2] - a[2]) * f)


def sample_appearance(
    rng: np.random.Generator, surface: SurfaceKind | None = None, detailed: bool = False
) -> SceneAppearance:
    """Draw a varied, plausible appearance (weather, light, surface, paint, camera artefacts).

    ``detailed``: also draw a :class:`TurbineStyle` (:func:`sample_style`), for half the scenes feathered
    blades (pitch 80-90 deg), a 1.4-2x stronger sun with auto-exposure, and on land (75 %) distant hills of
    0.3-3 deg over the horizon, after every other draw, so the rest of the appearance is the same as without it for
    the same generator state (the SITL flights' camera uses the classic look: their numbers stay comparable).
    """
    if surface is None:
        surface = SurfaceKind.SEA if rng.random() < 0.4 else SurfaceKind.LAND
    weather = rng.choice(["clear", "cloudy", "overcast", "low_sun"], p=[0.35, 0.3, 0.2, 0.15])
    sun_az = float(rng.uniform(0.0, 360.0))
    if weather == "overcast":
        g = rng.uniform(0.55, 0.8)
        zenith = _jitter(rng, (g * 0.92, g * 0.95, g), 0.04)
        horizon = _jitter(rng, (min(1.0, g + 0.12),) * 3, 0.03)  # type: ignore[arg-type]
        cover, sun_el = rng.uniform(0.85, 1.0), rng.uniform(15.0, 60.0)
        sun_strength, ambient = rng.uniform(0.05, 0.25), rng.uniform(0.7, 0.95)
        cloud = _jitter(rng, (g + 0.1, g + 0.1, g + 0.12), 0.03)
    elif weather == "low_sun":
        zenith = _jitter(rng, (0.28, 0.40, 0.70), 0.15)
        horizon = _jitter(rng, (0.95, 0.72, 0.50), 0.12)
        cover, sun_el = rng.uniform(0.0, 0.5), rng.uniform(2.0, 14.0)
        sun_strength, ambient = rng.uniform(0.6, 1.0), rng.uniform(0.3, 0.5)
        cloud = _jitter(rng, (0.95, 0.80, 0.70), 0.08)
    else:
        zenith = _jitter(rng, (0.25, 0.47, 0.85), 0.18)
        horizon = _jitter(rng, (0.72, 0.82, 0.93), 0.08)
        cover = rng.uniform(0.0, 0.35) if weather == "clear" else rng.uniform(0.35, 0.8)
        sun_el = rng.uniform(15.0, 70.0)
        sun_strength, ambient = rng.uniform(0.55, 0.9), rng.uniform(0.35, 0.55)
        cloud = _jitter(rng, (0.97, 0.97, 0.98), 0.03)
    haze = _lerp(horizon, (0.8, 0.82, 0.85), float(rng.uniform(0.0, 0.5)))
    if surface is SurfaceKind.SEA:
        deep = _jitter(rng, rng.choice([[0.05, 0.15, 0.24], [0.08, 0.20, 0.22], [0.10, 0.16, 0.20]]), 0.25)
        light = _jitter(rng, np.asarray(deep) * rng.uniform(1.4, 2.2), 0.1)
        ga, gb = deep, light
        period, stretch, contrast = rng.uniform(20.0, 120.0), rng.uniform(2.0, 5.0), rng.uniform(0.3, 0.9)
        glint = float(rng.uniform(0.2, 1.2)) * (1.0 - cover * 0.8)
    else:
        palettes = [
            ([0.25, 0.35, 0.15], [0.42, 0.42, 0.25]),  # green fields
            ([0.36, 0.32, 0.20], [0.55, 0.50, 0.32]),  # dry stubble
            ([0.20, 0.28, 0.14], [0.30, 0.24, 0.16]),  # grass and earth
            ([0.45, 0.43, 0.38], [0.30, 0.34, 0.22]),  # moor / rock
        ]
        a, b = palettes[int(rng.integers(len(palettes)))]
        ga, gb = _jitter(rng, a, 0.2), _jitter(rng, b, 0.2)
        period, stretch, contrast = rng.uniform(150.0, 900.0), rng.uniform(0.7, 1.6), rng.uniform(0.5, 1.3)
        glint = 0.0
    grey = rng.uniform(0.80, 0.96)
    paint = _jitter(rng, (grey, grey * rng.uniform(0.99, 1.01), grey * rng.uniform(0.99, 1.03)), 0.01)
    motion = float(rng.uniform(1.0, 6.0)) if rng.random() < 0.25 else 0.0
    defocus = float(rng.uniform(0.3, 1.5)) if rng.random() < 0.3 else 0.0
    app = SceneAppearance(
        surface=surface,
        sky_zenith_rgb=zenith,
        sky_horizon_rgb=horizon,
        cloud_cover=float(cover),
        cloud_rgb=cloud,
        cloud_shadow=float(rng.uniform(0.1, 0.45)),
        cloud_tile=int(rng.integers(N_TILES)),
        cloud_period_m=float(rng.uniform(1500.0, 6000.0)),
        cloud_height_m=float(rng.uniform(600.0, 3000.0)),
        cloud_offset=(float(rng.random()), float(rng.random())),
        ground_rgb_a=ga,
        ground_rgb_b=gb,
        ground_tile=int(rng.integers(N_TILES)),
        ground_period_m=float(period),
        ground_contrast=float(contrast),
        ground_offset=(float(rng.random()), float(rng.random())),
        ground_angle_deg=float(rng.uniform(0.0, 180.0)),
        ground_stretch=float(stretch),
        glint=glint,
        haze_rgb=haze,
        visibility_m=float(np.exp(rng.uniform(np.log(1500.0), np.log(20000.0)))),
        sun_azimuth_deg=sun_az,
        sun_elevation_deg=float(sun_el),
        sun_strength=float(sun_strength),
        ambient=float(ambient),
        specular=float(rng.uniform(0.03, 0.25)),
        paint_rgb=paint,
        nacelle_shade=float(rng.uniform(0.9, 1.02)),
        tip_bands=bool(rng.random() < 0.2),
        base_band=bool(surface is SurfaceKind.SEA and rng.random() < 0.75),
        blade_pitch_deg=float(rng.uniform(-2.0, 12.0)),
        exposure=float(np.exp(rng.normal(0.0, 0.18))),
        defocus_sigma_px=defocus,
        motion_blur_px=motion,
        motion_blur_angle_deg=float(rng.uniform(0.0, 180.0)),
        noise_sigma=float(rng.uniform(0.003, 0.03)),
        jpeg_quality=int(rng.integers(35, 96)),
        seed=int(rng.integers(2**31 - 1)),
    )
    if detailed:
        style = sample_style(rng)
        # Inspections are flown with the rotor stopped and, on most sites, the blades feathered (pitched to
        # 80-90 deg, chord along the wind: a parked turbine's state, e.g. the NREL 5-MW's parked load cases at 90 deg).
        pitch = float(rng.uniform(80.0, 90.0)) if rng.random() < 0.5 else app.blade_pitch_deg
        # Direct sun is 5-10x the sky's light on a surface facing it: sunlit white paint is far brighter than
        # the sky, and the camera's auto-exposure then darkens the sky (classic: sun and sky of similar weight).
        sun = app.sun_strength * float(rng.uniform(1.4, 2.0)) if app.sun_strength > 0.3 else app.sun_strength
        relief = 0.0 if surface is SurfaceKind.SEA or rng.random() < 0.25 else float(rng.uniform(0.3, 3.0))
        app = replace(app, style=style, blade_pitch_deg=pitch, sun_strength=min(sun, 3.0), auto_exposure=True,
                      horizon_relief_deg=relief, horizon_haze=float(rng.uniform(0.35, 0.8)))
    return app


# ---- procedural noise tiles -------------------------------------------------------------------------
@lru_cache(maxsize=N_TILES)
def noise_tile(index: int) -> NDArray[np.float32]:
    """Periodic fractal (1/f^1.8 spectrum) noise, float32 (TILE_SIZE, TILE_SIZE), values in 0..1.

    Periodic, so texture look-ups may wrap (``cv2.BORDER_WRAP``) without seams. Built once per tile
    from a fixed seed: identical in every process.
    """
    if not 0 <= index < N_TILES:
        raise ValidationError(f"noise tile index must be within [0, {N_TILES - 1}], got {index}")
    rng = np.random.default_rng(1000 + index)
    n = TILE_SIZE
    f = np.fft.fftfreq(n) * n
    fr = np.sqrt(f[:, None] ** 2 + f[None, :] ** 2)
    fr[0, 0] = 1.0
    amp = fr ** (-1.8)
    amp[0, 0] = 0.0
    spec = amp * np.exp(2j * np.pi * rng.random((n, n)))
    img = np.real(np.fft.ifft2(spec))
    lo, hi = np.percentile(img, [0.5, 99.5])
    out = np.clip((img - lo) / (hi - lo), 0.0, 1.0).astype(np.float32)
    out.setflags(write=False)
    return out


# ---- camera effects ------------------------------------------------------------------------------------
def _motion_kernel(length_px: float, angle_deg: float) -> NDArray[np.float32]:
    """Normalised line kernel of ``length_px`` at ``angle_deg`` (bilinear splats of dense samples)."""
    n = (int(np.ceil(length_px)) + 2) | 1
    k = np.zeros((n, n), dtype=np.float64)
    c = (n - 1) / 2.0
    a = np.radians(angle_deg)
    t = np.linspace(-0.5, 0.5, max(8, int(8 * length_px)))
    x, y = c + t * length_px * np.cos(a), c + t * length_px * np.sin(a)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    for dx, dy, w in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        np.add.at(k, (np.clip(y0 + dy, 0, n - 1), np.clip(x0 + dx, 0, n - 1)), w)
    return (k / k.sum()).astype(np.float32)


#: Shape of the per-process sensor-noise bank (rows, cols, 3) and the std of its int8 values.
_NOISE_BANK_SHAPE = (960, 1280, 3)
_NOISE_BANK_STD = 32.0


@lru_cache(maxsize=1)
def _noise_bank() -> NDArray[np.int8]:
    """Sensor noise: full-resolution luminance plus half-resolution chroma (what a Bayer sensor shows).

    Built once per process from a fixed seed; images take crops of it at seeded offsets, which is
    ~50x faster than drawing fresh Gaussian noise per image.
    """
    rng = np.random.default_rng(7)
    h, w, _ = _NOISE_BANK_SHAPE
    lum = rng.standard_normal((h, w, 1), dtype=np.float32)
    chroma = rng.standard_normal((h // 2, w // 2, 3), dtype=np.float32)
    chroma = np.repeat(np.repeat(chroma, 2, axis=0), 2, axis=1)
    bank = (lum + 0.5 * chroma) * np.float32(_NOISE_BANK_STD / np.sqrt(1.25))
    out = np.clip(np.rint(bank), -127, 127).astype(np.int8)
    out.setflags(write=False)
    return out


def _noise(h: int, w: int, seed: int) -> NDArray[np.int8] | NDArray[np.float32]:
    """Zero-mean noise (h, w, 3) with std ``_NOISE_BANK_STD``, deterministic for ``seed``."""
    bh, bw, _ = _NOISE_BANK_SHAPE
    rng = np.random.default_rng(seed)
    if h <= bh // 2 and w <= bw // 2:
        oy, ox = int(rng.integers(bh - h + 1)), int(rng.integers(bw - w + 1))
        return _noise_bank()[oy : oy + h, ox : ox + w]
    return rng.standard_normal((h, w, 3), dtype=np.float32) * np.float32(_NOISE_BANK_STD)


def apply_camera_effects(
    image: NDArray[np.float32], app: SceneAppearance, jpeg: bool = True
) -> NDArray[np.uint8]:
    """Defocus / motion blur, exposure, sensor noise, 8-bit quantisation and (optionally) JPEG.

    Args:
        image: float32 (H, W, 3) RGB display values (about 0..1; exposure may push them past 1: clipped).
        app: the appearance (its ``seed`` fixes the noise realisation).
        jpeg: apply the JPEG round trip when ``app.jpeg_quality`` is set.
    Returns:
        uint8 (H, W, 3) RGB.
    """
    img = image
    if app.defocus_sigma_px > 0.05:
        img = cv2.GaussianBlur(img, (0, 0), app.defocus_sigma_px)
    if app.motion_blur_px >= 1.0:
        img = cv2.filter2D(img, -1, _motion_kernel(app.motion_blur_px, app.motion_blur_angle_deg))
    gain = 255.0 * app.exposure
    if app.auto_exposure:
        # Average metering to a mean of 0.55 (a sky-filled frame keeps a bright sky), within 0.6x..2x.
        lum = cv2.cvtColor(img[::4, ::4], cv2.COLOR_RGB2GRAY)
        gain *= float(np.clip(0.55 / max(float(lum.mean()), 1e-3), 0.6, 2.0))
    if app.noise_sigma > 0.0:
        h, w = img.shape[:2]
        noise = _noise(h, w, app.seed)
        img = cv2.addWeighted(img, gain, noise, app.noise_sigma * 255.0 / _NOISE_BANK_STD, 0.0, dtype=cv2.CV_32F)
        gain = 1.0
    u8 = cv2.convertScaleAbs(cv2.max(img, (0.0, 0.0, 0.0, 0.0)), alpha=gain)  # rounds and saturates
    if jpeg and app.jpeg_quality is not None:
        u8 = jpeg_round_trip(u8, app.jpeg_quality)
    return u8


def jpeg_round_trip(image_rgb: NDArray[np.uint8], quality: int) -> NDArray[np.uint8]:
    """Encode and decode as JPEG at ``quality`` (1..100): the artefacts a real video link adds."""
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValidationError("JPEG encoding failed")
    dec = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return cv2.cvtColor(dec, cv2.COLOR_BGR2RGB)
