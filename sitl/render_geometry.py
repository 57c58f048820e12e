"""The solids the renderer ray-casts: analytic primitives of a turbine in world NED metres.

Classic geometry (:func:`turbine_primitives` without a style, what the SITL flights render):

- tower: a truncated cone from ``tower_base_diameter_m`` to ``tower_top_diameter_m``, split into
  segments (tighter screen bounding boxes);
- nacelle: a box along the (tilted) nacelle axis, from just behind the hub back over the tower top;
- hub: an ellipsoidal spinner around the skeleton's hub point;
- blades: tapered elliptic cones (chord root -> tip, thickness a fraction of the chord) centred on the
  hub -> tip axis, pitched by ``SceneAppearance.blade_pitch_deg``.

Detailed geometry (:func:`detailed_primitives`, a :class:`~sitl.appearance.TurbineStyle`): blades of eight
elliptic segments following a reference planform (root cylinder, largest chord at about a fifth of the span,
taper to the tip), twisted along the span and placed about a pitch axis at 50 % (root) to 25-38 % (outboard) of
the chord; box, round or egg nacelles; an ellipsoid or cone spinner; tower flanges and a door. In both, the
skeleton's hub -> tip segment is the blade's pitch axis: the blade label (:mod:`companion.core.heatmaps`) is
that axis projected, at any apparent width.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum
from functools import lru_cache

import numpy as np

from companion.core.frames import FloatArray
from companion.core.skeleton import TurbineModel
from sitl.appearance import (
    MAT_BASE_BAND,
    MAT_DOOR,
    MAT_LOGO,
    MAT_NACELLE,
    MAT_PAINT,
    MAT_TIP_BAND,
    NacelleShape,
    SceneAppearance,
    TurbineStyle,
)


class Part(IntEnum):
    """Values of :attr:`RenderResult.part_mask`."""

    BACKGROUND = 0
    TOWER = 1
    NACELLE = 2
    HUB = 3
    BLADE = 4


class Kind(IntEnum):
    CONE = 0
    ELLIPSOID = 1
    BOX = 2


@dataclass(frozen=True)
class Primitive:
    """One analytic solid in world NED metres.

    Local coordinates are ``scale * (axes @ (p - origin))`` (``axes`` rows are unit local axes).
    CONE: ``x^2 + y^2 = (r0 + k z)^2`` for ``0 <= z <= length`` (z in metres, x/y possibly scaled);
    ELLIPSOID: unit sphere; BOX: the cube ``[-1, 1]^3``. ``corners_ned_m`` (8, 3) bound the solid.
    ``bands``: (z_from, z_to, material) along a cone's axis, offset by ``z_offset`` (e.g. the blade
    span position of the segment's start).
    """

    kind: Kind
    part: Part
    material: int
    origin_ned_m: FloatArray
    axes: FloatArray
    scale: FloatArray
    corners_ned_m: FloatArray
    r0: float = 0.0
    k: float = 0.0
    length: float = 0.0
    z_offset: float = 0.0
    bands: tuple[tuple[float, float, int], ...] = ()
    #: Blade segments of the detailed style: local x runs towards the trailing edge, the leading edge
    #: (local x < 0) erodes from this span position (m) outwards (inf: no erosion) ...
    erosion_from_m: float = float("inf")
    #: ... and the paint takes the style's soiling.
    soil: bool = False
    #: Hits on the inner face (a ray in through an open end) do not count: overlapping segments of a body
    #: (the detailed blade's) then show no seams where a fatter segment ends.
    outer_only: bool = False


_BITS = np.array([[(i >> 0) & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], dtype=np.float64)


def _corners(origin: FloatArray, axes: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray:
    local = lo[None, :] + _BITS * (hi - lo)[None, :]
    return origin[None, :] + local @ axes


def _cross(a: FloatArray, b: FloatArray) -> FloatArray:
    """``np.cross`` of two 3-vectors (without its axis handling, ~20x faster)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _unit(v: FloatArray) -> FloatArray:
    return v / np.linalg.norm(v)


def _unit3(v: FloatArray) -> FloatArray:
    """``_unit`` of a 3-vector, without ``np.linalg.norm``'s overhead (detailed geometry)."""
    return v / math.sqrt(float(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]))


#: Blade segments: span fractions, chord fraction of the root chord at each boundary is set below.
_BLADE_SPLITS = (0.0, 0.22, 0.6, 1.0)
_BLADE_THICKNESS = (0.42, 0.3, 0.24)  # thickness / chord per segment
_TOWER_SEGMENTS = 4


def turbine_primitives(
    model: TurbineModel,
    blade_pitch_deg: float = 4.0,
    tip_bands: bool = False,
    base_band: bool = False,
    style: TurbineStyle | None = None,
) -> tuple[Primitive, ...]:
    """The solids of one turbine (tower, nacelle, hub, blades) in world NED metres.

    ``style`` None: the classic primitives (module docstring); else :func:`detailed_primitives`.
    """
    if style is not None:
        return detailed_primitives(model, float(blade_pitch_deg), bool(tip_bands), bool(base_band), style)
    return _turbine_primitives(model, float(blade_pitch_deg), bool(tip_bands), bool(base_band))


@lru_cache(maxsize=256)
def _turbine_primitives(
    model: TurbineModel, blade_pitch_deg: float, tip_bands: bool, base_band: bool
) -> tuple[Primitive, ...]:
    ap = model.appearance
    sk = model.skeleton()
    base, top, hub = sk.points_ned_m[0], sk.points_ned_m[1], sk.points_ned_m[2]
    tips = sk.points_ned_m[3:]
    up = np.array([0.0, 0.0, -1.0])
    prims: list[Primitive] = []

    # Tower: cone along world up, extended a little into the nacelle so the two always meet.
    rb, rt = ap.tower_base_diameter_m / 2.0, ap.tower_top_diameter_m / 2.0
    H = model.tower_height_m
    k_t = (rt - rb) / H
    h_ext = H + 0.3 * ap.nacelle_height_m
    t_axes = np.stack([np.array([1.0, 0.0, 0.0]), np.array([0.0, -1.0, 0.0]), up])  # right-handed
    bands_t = ((-1.0, min(0.14 * H, 20.0), MAT_BASE_BAND),) if base_band else ()
    edges = np.linspace(0.0, h_ext, _TOWER_SEGMENTS + 1)
    for z0, z1 in zip(edges[:-1], edges[1:], strict=True):
        o = base + up * z0
        r_lo = rb + k_t * z0
        rmax = max(r_lo, rb + k_t * z1)
        prims.append(
            Primitive(
                Kind.CONE, Part.TOWER, MAT_PAINT, o, t_axes, np.ones(3),
                _corners(o, t_axes, np.array([-rmax, -rmax, 0.0]), np.array([rmax, rmax, z1 - z0])),
                r0=r_lo, k=k_t, length=float(z1 - z0), z_offset=float(z0), bands=bands_t,
            )
        )

    # Nacelle: a box on the tilted rotor axis, its front just behind the hub centre.
    a = model.rotor_axis_ned
    up_n = _unit(up - np.dot(up, a) * a)
    side_n = np.cross(up_n, a)
    n_axes = np.stack([a, side_n, up_n])
    yaw = np.radians(model.nacelle_yaw_deg)
    a_h = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    L, Wn, Hn = ap.nacelle_length_m, ap.nacelle_width_m, ap.nacelle_height_m
    front = model.hub_overhang_m - 0.25 * ap.hub_diameter_m
    centre = top + a_h * (front - L / 2.0) + up * (Hn / 2.0)
    half = np.array([L / 2.0, Wn / 2.0, Hn / 2.0])
    prims.append(
        Primitive(
            Kind.BOX, Part.NACELLE, MAT_NACELLE, centre, n_axes, 1.0 / half, _corners(centre, n_axes, -half, half)
        )
    )

    # Hub: an ellipsoidal spinner, pointing upwind.
    d = ap.hub_diameter_m
    h_axes = np.stack([a, up_n, side_n])
    h_centre = hub + a * (0.2 * d)
    semi = np.array([0.65 * d, 0.5 * d, 0.5 * d])
    prims.append(
        Primitive(Kind.ELLIPSOID, Part.HUB, MAT_PAINT, h_centre, h_axes, 1.0 / semi,
                  _corners(h_centre, h_axes, -semi, semi))
    )

    # Blades: tapered elliptic cones, chord in the rotor plane turned by the pitch angle.
    Lb = model.blade_length_m
    c_root, c_tip = ap.blade_root_chord_m, ap.blade_tip_chord_m
    chord_at = {0.0: 0.72 * c_root, 0.22: c_root, 0.6: c_root + (c_tip - c_root) * (0.6 - 0.22) / 0.78, 1.0: c_tip}
    bands_b = ((0.9 * Lb, Lb + 1.0, MAT_TIP_BAND), (0.72 * Lb, 0.8 * Lb, MAT_TIP_BAND)) if tip_bands else ()
    p = np.radians(blade_pitch_deg)
    for tip in tips:
        b = _unit(tip - hub)
        c0 = _unit(np.cross(a, b))
        chord = np.cos(p) * c0 + np.sin(p) * a
        thick = np.cross(b, chord)
        b_axes = np.stack([chord, thick, b])
        for i in range(len(_BLADE_SPLITS) - 1):
            f0, f1 = _BLADE_SPLITS[i], _BLADE_SPLITS[i + 1]
            z0, z1 = f0 * Lb, f1 * Lb
            r_lo, r_hi = chord_at[f0] / 2.0, chord_at[f1] / 2.0
            ratio = _BLADE_THICKNESS[i]
            rmax = max(r_lo, r_hi)
            o = hub + b * z0
            prims.append(
                Primitive(
                    Kind.CONE, Part.BLADE, MAT_PAINT, o, b_axes, np.array([1.0, 1.0 / ratio, 1.0]),
                    _corners(o, b_axes, np.array([-rmax, -rmax * ratio, 0.0]), np.array([rmax, rmax * ratio, z1 - z0])),
                    r0=r_lo, k=(r_hi - r_lo) / (z1 - z0), length=z1 - z0, z_offset=z0, bands=bands_b,
                )
            )
    return tuple(prims)


#: Beyond this distance (m) from the camera, a wind farm's other turbines get the classic primitives: their
#: details are below a pixel there (a 3 m chord is 2-3 px at 250 m with a 70 deg, 320 px wide camera).
DETAIL_RANGE_M = 250.0


def style_for(m: TurbineModel, k: int, c: FloatArray, app: SceneAppearance) -> TurbineStyle | None:
    """The style turbine ``k`` of a render is drawn with: the appearance's for the first turbine and any other
    within :data:`DETAIL_RANGE_M` of the camera centre ``c``, else None (classic)."""
    if app.style is None or k == 0:
        return app.style
    return app.style if float(np.linalg.norm(m.skeleton().points_ned_m[2] - c)) < DETAIL_RANGE_M else None



# ---- detailed geometry ------------------------------------------------------------------------------------
#: Span fractions of the detailed blade's segment ends after the root cylinder and the largest chord.
_OUTBOARD = (0.35, 0.5, 0.68, 0.85, 1.0)
#: Thickness / chord of the detailed blade's segments: root cylinder, transition, up to the largest chord,
#: then the five outboard segments (reference blades: 100 % at the root, ~40 % at the largest chord, 18-21 %
#: outboard).
_DETAILED_THICKNESS = (1.0, 0.7, 0.42, 0.3, 0.24, 0.21, 0.19, 0.18)


def _detailed_nodes(style: TurbineStyle) -> tuple[float, ...]:
    s = style.max_chord_span
    return (0.0, 0.04, 0.5 * (0.04 + s), s, *_OUTBOARD)


def _detailed_chord(model: TurbineModel, style: TurbineStyle, f: float) -> float:
    """The detailed blade's chord (m) at span fraction ``f`` (0 hub centre, 1 tip)."""
    ap = model.appearance
    c_max, c_tip = ap.blade_root_chord_m, ap.blade_tip_chord_m
    s = style.max_chord_span
    d_root = style.root_diameter_frac * c_max
    if f <= 0.04:
        return d_root
    if f <= s:
        # a quick widening from the cylinder (most of it in the first half of the transition)
        x = (f - 0.04) / (s - 0.04)
        return d_root + (c_max - d_root) * float(np.sin(0.5 * np.pi * x))
    return c_tip + (c_max - c_tip) * ((1.0 - f) / (1.0 - s)) ** 1.25


def _detailed_twist_deg(style: TurbineStyle, f: float) -> float:
    s = style.max_chord_span
    if f <= s:
        return style.twist_deg
    return style.twist_deg * ((1.0 - f) / (1.0 - s)) ** 1.6


def _pitch_axis_frac(style: TurbineStyle, f: float) -> float:
    """Chord fraction (from the leading edge) of the pitch axis at span fraction ``f``."""
    s = style.max_chord_span
    if f <= 0.04:
        return 0.5
    if f >= s:
        return style.pitch_axis_frac
    return 0.5 + (style.pitch_axis_frac - 0.5) * (f - 0.04) / (s - 0.04)


def blade_chord_m(model: TurbineModel, span_frac: float, style: TurbineStyle | bool | None = None) -> float:
    """The rendered blade's chord (m) at ``span_frac`` of its length: classic (``style`` None / False) or detailed.

    ``style`` True: the default :class:`~sitl.appearance.TurbineStyle`.
    """
    f = float(np.clip(span_frac, 0.0, 1.0))
    if style is True:
        style = TurbineStyle()
    if isinstance(style, TurbineStyle):
        return _detailed_chord(model, style, f)
    ap = model.appearance
    c_root, c_tip = ap.blade_root_chord_m, ap.blade_tip_chord_m
    fs = (0.0, 0.22, 0.6, 1.0)
    cs = (0.72 * c_root, c_root, c_root + (c_tip - c_root) * (0.6 - 0.22) / 0.78, c_tip)
    return float(np.interp(f, fs, cs))


def _cone(
    part: Part, material: int, p0: FloatArray, p1: FloatArray, across: FloatArray, r0: float, r1: float,
    ratio: float = 1.0, **kw: object,
) -> Primitive:
    """An elliptic cone from ``p0`` to ``p1`` (radius ``r0`` -> ``r1`` along ``across``, ``ratio`` times that
    the other way)."""
    ez = _unit3(p1 - p0)
    ex = _unit3(across - np.dot(across, ez) * ez)
    ey = _cross(ez, ex)
    axes = np.array([ex, ey, ez])
    length = math.dist(p1, p0)
    rmax = max(r0, r1)
    corners = _corners(p0, axes, np.array([-rmax, -rmax * ratio, 0.0]), np.array([rmax, rmax * ratio, length]))
    return Primitive(
        Kind.CONE, part, material, p0, axes, np.array([1.0, 1.0 / ratio, 1.0]), corners,
        r0=r0, k=(r1 - r0) / length, length=length, **kw,  # type: ignore[arg-type]
    )


def _ellipsoid(part: Part, material: int, centre: FloatArray, axes: FloatArray, semi: FloatArray) -> Primitive:
    return Primitive(Kind.ELLIPSOID, part, material, centre, axes, 1.0 / semi, _corners(centre, axes, -semi, semi))


def _box(part: Part, material: int, centre: FloatArray, axes: FloatArray, half: FloatArray) -> Primitive:
    return Primitive(Kind.BOX, part, material, centre, axes, 1.0 / half, _corners(centre, axes, -half, half))


@lru_cache(maxsize=256)
def detailed_primitives(
    model: TurbineModel, blade_pitch_deg: float, tip_bands: bool, base_band: bool, style: TurbineStyle
) -> tuple[Primitive, ...]:
    """The detailed solids of one turbine (module docstring); same skeleton, same parts as the classic ones."""
    ap = model.appearance
    sk = model.skeleton()
    base, top, hub = sk.points_ned_m[0], sk.points_ned_m[1], sk.points_ned_m[2]
    tips = sk.points_ned_m[3:]
    up = np.array([0.0, 0.0, -1.0])
    north = np.array([1.0, 0.0, 0.0])
    prims: list[Primitive] = []
    soil = style.soiling > 0.0

    # Tower: the classic cone segments, then flanges (thin rings) and the door.
    rb, rt = ap.tower_base_diameter_m / 2.0, ap.tower_top_diameter_m / 2.0
    H = model.tower_height_m
    k_t = (rt - rb) / H
    h_ext = H + 0.3 * ap.nacelle_height_m
    bands_t = ((-1.0, min(0.14 * H, 20.0), MAT_BASE_BAND),) if base_band else ()
    edges = np.linspace(0.0, h_ext, _TOWER_SEGMENTS + 1)
    for z0, z1 in zip(edges[:-1], edges[1:], strict=True):
        prims.append(
            _cone(Part.TOWER, MAT_PAINT, base + up * z0, base + up * z1, north, rb + k_t * z0, rb + k_t * z1,
                  z_offset=float(z0), bands=bands_t, soil=soil)
        )
    for i in range(style.flanges):
        z = H * (i + 1) / (style.flanges + 1)
        r = rb + k_t * z + max(0.04, 0.012 * rb)
        prims.append(_cone(Part.TOWER, MAT_PAINT, base + up * (z - 0.12), base + up * (z + 0.12), north, r, r))
    if style.door:
        az = np.radians(style.door_azimuth_deg)
        out = np.array([np.cos(az), np.sin(az), 0.0])
        z_door = 0.3 + 1.1 if not base_band else min(0.14 * H, 20.0) + 1.2
        centre = base + up * z_door + out * (rb + k_t * z_door)
        prims.append(_box(Part.TOWER, MAT_DOOR, centre, np.stack([out, _cross(up, out), up]),
                          np.array([0.06, 0.5, 1.1])))

    # Nacelle along the tilted rotor axis, its front just behind the hub centre.
    a = model.rotor_axis_ned
    up_n = _unit3(up - np.dot(up, a) * a)
    side_n = _cross(up_n, a)
    n_axes = np.stack([a, side_n, up_n])
    yaw = np.radians(model.nacelle_yaw_deg)
    a_h = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    L, Wn, Hn = ap.nacelle_length_m, ap.nacelle_width_m, ap.nacelle_height_m
    front = model.hub_overhang_m - 0.25 * ap.hub_diameter_m
    centre = top + a_h * (front - L / 2.0) + up * (Hn / 2.0)
    if style.nacelle is NacelleShape.BOX:
        prims.append(_box(Part.NACELLE, MAT_NACELLE, centre, n_axes, np.array([L / 2.0, Wn / 2.0, Hn / 2.0])))
        if style.logo:  # a thin panel on each side, towards the rear
            for sgn in (-1.0, 1.0):
                at = centre - a * (0.12 * L) + side_n * (sgn * (Wn / 2.0 + 0.02)) + up_n * (0.1 * Hn)
                prims.append(_box(Part.NACELLE, MAT_LOGO, at, n_axes, np.array([0.22 * L, 0.02, 0.11 * Hn])))
    elif style.nacelle is NacelleShape.ROUND:
        rear = centre - a * (L / 2.0 - 0.15 * L)
        fr = centre + a * (L / 2.0)
        prims.append(_cone(Part.NACELLE, MAT_NACELLE, rear, fr, side_n, Wn / 2.0, 0.92 * Wn / 2.0, Hn / Wn))
        prims.append(_ellipsoid(Part.NACELLE, MAT_NACELLE, rear, n_axes, np.array([0.15 * L, Wn / 2.0, Hn / 2.0])))
    else:
        prims.append(_ellipsoid(Part.NACELLE, MAT_NACELLE, centre + up * (0.05 * Hn), n_axes,
                                np.array([0.55 * L, 0.58 * Wn, 0.62 * Hn])))

    # Spinner: the classic ellipsoid, or a cone nose on a short ellipsoid back.
    d = ap.hub_diameter_m
    h_axes = np.stack([a, up_n, side_n])
    if style.cone_spinner:
        prims.append(_ellipsoid(Part.HUB, MAT_PAINT, hub, h_axes, np.array([0.3 * d, 0.5 * d, 0.5 * d])))
        prims.append(_cone(Part.HUB, MAT_PAINT, hub, hub + a * (0.95 * d), up_n, 0.5 * d, 0.04 * d))
    else:
        semi = np.array([0.65 * d, 0.5 * d, 0.5 * d])
        prims.append(_ellipsoid(Part.HUB, MAT_PAINT, hub + a * (0.2 * d), h_axes, semi))

    # Blades: segments along the planform; chord turned by pitch + twist, centred on the chord's middle, which
    # lies (0.5 - pitch axis fraction) chords towards the trailing edge from the pitch axis (hub -> tip).
    Lb = model.blade_length_m
    bands_b = ((0.9 * Lb, Lb + 1.0, MAT_TIP_BAND), (0.72 * Lb, 0.8 * Lb, MAT_TIP_BAND)) if tip_bands else ()
    nodes = _detailed_nodes(style)
    erosion_from = 0.65 * Lb if style.erosion > 0.0 else float("inf")
    for tip in tips:
        b = _unit3(tip - hub)
        c0 = _unit3(_cross(a, b))  # towards the trailing edge in the rotor plane (the blade moves along -c0)
        for i in range(len(nodes) - 1):
            f0, f1 = nodes[i], nodes[i + 1]
            th = np.radians(blade_pitch_deg + _detailed_twist_deg(style, 0.5 * (f0 + f1)))
            te = np.cos(th) * c0 - np.sin(th) * a  # leading edge = -te: into the relative wind
            c_lo, c_hi = _detailed_chord(model, style, f0), _detailed_chord(model, style, f1)
            o_lo = (0.5 - _pitch_axis_frac(style, f0)) * c_lo
            o_hi = (0.5 - _pitch_axis_frac(style, f1)) * c_hi
            p0 = hub + b * (f0 * Lb) + te * o_lo
            p1 = hub + b * (f1 * Lb) + te * o_hi
            # Each segment reaches back inside the one before (by up to a chord): through the fatter segment's
            # open end, the ray finds this one, not a seam.
            back = 0.0 if i == 0 else min(c_lo, 0.5 * (nodes[i] - nodes[i - 1]) * Lb)
            ez = (p1 - p0) / math.dist(p1, p0)
            k = (c_hi - c_lo) / 2.0 / math.dist(p1, p0)
            prims.append(
                _cone(Part.BLADE, MAT_PAINT, p0 - ez * back, p1, te, max(c_lo / 2.0 - k * back, 0.05), c_hi / 2.0,
                      _DETAILED_THICKNESS[i], z_offset=float(f0 * Lb - back), bands=bands_b,
                      erosion_from_m=erosion_from, soil=soil, outer_only=True)
            )
    return tuple(prims)


def blade_apparent_width_m(
    model: TurbineModel,
    blade: int,
    span_frac: float,
    view_dir_ned: FloatArray,
    blade_pitch_deg: float,
    style: TurbineStyle | None = None,
) -> float:
    """Width (m) of the rendered blade's silhouette at ``span_frac``, seen along ``view_dir_ned`` (unit vector).

    The elliptic section (chord along the pitched and, detailed, twisted chord direction; thickness its segment's
    share of the chord) projected across the blade's axis and the line of sight: face-on it is the chord, edge-on
    (a feathered blade seen from the front) the thickness.
    """
    f = float(np.clip(span_frac, 0.0, 1.0))
    sk = model.skeleton()
    hub, tip = sk.points_ned_m[2], sk.points_ned_m[3 + blade]
    b = _unit(tip - hub)
    a = model.rotor_axis_ned
    c0 = _unit(np.cross(a, b))
    if style is None:
        th = np.radians(blade_pitch_deg)
        chord_dir = np.cos(th) * c0 + np.sin(th) * a
        i = min(int(np.searchsorted(_BLADE_SPLITS, f, side="right")) - 1, len(_BLADE_THICKNESS) - 1)
        ratio = _BLADE_THICKNESS[max(i, 0)]
    else:
        th = np.radians(blade_pitch_deg + _detailed_twist_deg(style, f))
        chord_dir = np.cos(th) * c0 - np.sin(th) * a
        nodes = _detailed_nodes(style)
        i = min(int(np.searchsorted(nodes, f, side="right")) - 1, len(_DETAILED_THICKNESS) - 1)
        ratio = _DETAILED_THICKNESS[max(i, 0)]
    chord = blade_chord_m(model, f, style)
    thick_dir = np.cross(b, chord_dir)
    m = np.cross(b, np.asarray(view_dir_ned, dtype=np.float64))
    n = float(np.linalg.norm(m))
    if n < 1e-9:  # looking along the blade
        return chord
    m /= n
    return 2.0 * float(np.hypot(0.5 * chord * float(m @ chord_dir), 0.5 * chord * ratio * float(m @ thick_dir)))
