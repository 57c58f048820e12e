"""The turbine skeleton of the paper: 6 points, 5 lines, their classes and points sampled along lines.

Geometry in world NED metres. The nacelle axis points from the tower top towards the hub;
``nacelle_yaw_deg`` is its azimuth (0 = north, 90 = east). The rotor faces along that axis (the hub is
upwind of the tower, as on almost every modern turbine), tilted up by ``rotor_tilt_deg``.
Blade 1 points at ``rotor_phase_deg`` measured in the rotor plane from straight up, turning clockwise as
seen from in front of the rotor (looking back along the nacelle axis); blades 2 and 3 follow at 120 deg.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from companion.core.frames import FloatArray
from companion.errors import ValidationError, require_finite


class PointClass(IntEnum):
    """Point heatmap channels (the paper's point classes)."""

    BASE = 0
    TOP = 1
    HUB = 2
    TIP = 3


class LineClass(IntEnum):
    """Line heatmap channels (the paper's line classes)."""

    TOWER = 0
    TOWER_HUB = 1
    BLADE = 2


N_POINT_CLASSES = len(PointClass)
N_LINE_CLASSES = len(LineClass)

#: Index of each skeleton point in :attr:`Skeleton.points_ned_m`.
POINT_NAMES = ("base", "top", "hub", "tip1", "tip2", "tip3")
POINT_CLASSES: tuple[PointClass, ...] = (
    PointClass.BASE,
    PointClass.TOP,
    PointClass.HUB,
    PointClass.TIP,
    PointClass.TIP,
    PointClass.TIP,
)
#: The 5 lines as (start point index, end point index).
LINES: tuple[tuple[int, int], ...] = ((0, 1), (1, 2), (2, 3), (2, 4), (2, 5))
LINE_CLASSES: tuple[LineClass, ...] = (
    LineClass.TOWER,
    LineClass.TOWER_HUB,
    LineClass.BLADE,
    LineClass.BLADE,
    LineClass.BLADE,
)


@dataclass(frozen=True)
class TurbineAppearance:
    """Dimensions the renderer needs beyond the skeleton (metres); the estimator ignores them."""

    tower_base_diameter_m: float = 4.2
    tower_top_diameter_m: float = 2.6
    nacelle_length_m: float = 10.0
    nacelle_height_m: float = 3.6
    nacelle_width_m: float = 3.6
    hub_diameter_m: float = 3.2
    blade_root_chord_m: float = 3.2
    blade_tip_chord_m: float = 0.6
    paint_rgb: tuple[float, float, float] = (0.92, 0.93, 0.94)

    def __post_init__(self) -> None:
        vals = [
            self.tower_base_diameter_m,
            self.tower_top_diameter_m,
            self.nacelle_length_m,
            self.nacelle_height_m,
            self.nacelle_width_m,
            self.hub_diameter_m,
            self.blade_root_chord_m,
            self.blade_tip_chord_m,
        ]
        require_finite("turbine appearance", vals)
        if min(vals) <= 0.0:
            raise ValidationError("turbine appearance dimensions must all be positive")
        if not all(0.0 <= c <= 1.0 for c in self.paint_rgb):
            raise ValidationError(f"paint_rgb must be within 0..1, got {self.paint_rgb}")


@dataclass(frozen=True)
class TurbineModel:
    """Known size and placement of one turbine (metres, degrees; world NED)."""

    base_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tower_height_m: float = 78.0
    hub_overhang_m: float = 4.5
    hub_height_above_top_m: float = 2.0
    nacelle_yaw_deg: float = 0.0
    blade_length_m: float = 45.0
    rotor_phase_deg: float = 0.0
    rotor_tilt_deg: float = 5.0
    name: str = "turbine"
    appearance: TurbineAppearance = TurbineAppearance()

    def __post_init__(self) -> None:
        require_finite("turbine base_ned_m", self.base_ned_m)
        require_finite(
            "turbine parameters",
            [
                self.tower_height_m,
                self.hub_overhang_m,
                self.hub_height_above_top_m,
                self.nacelle_yaw_deg,
                self.blade_length_m,
                self.rotor_phase_deg,
                self.rotor_tilt_deg,
            ],
        )
        checks = [
            ("tower_height_m", self.tower_height_m, 5.0, 300.0),
            ("hub_overhang_m", self.hub_overhang_m, 0.0, 30.0),
            ("hub_height_above_top_m", self.hub_height_above_top_m, -10.0, 20.0),
            ("blade_length_m", self.blade_length_m, 1.0, 150.0),
            ("rotor_tilt_deg", self.rotor_tilt_deg, -15.0, 15.0),
            ("nacelle_yaw_deg", self.nacelle_yaw_deg, -360.0, 360.0),
            ("rotor_phase_deg", self.rotor_phase_deg, -360.0, 360.0),
        ]
        for name, v, lo, hi in checks:
            if not lo <= v <= hi:
                raise ValidationError(f"turbine {name} must be within [{lo}, {hi}], got {v}")
        hub_height = self.tower_height_m + self.hub_height_above_top_m
        if self.blade_length_m >= hub_height - 1.0:
            raise ValidationError(
                f"turbine blade_length_m ({self.blade_length_m}) must be shorter than the hub height "
                f"({hub_height:.1f} m)"
            )

    # ---- derived geometry -------------------------------------------------------------------------
    @property
    def rotor_axis_ned(self) -> FloatArray:
        """Unit vector from the tower top towards the hub and beyond (the way the rotor faces)."""
        yaw, tilt = np.radians(self.nacelle_yaw_deg), np.radians(self.rotor_tilt_deg)
        return np.array([np.cos(yaw) * np.cos(tilt), np.sin(yaw) * np.cos(tilt), -np.sin(tilt)])

    def rotor_basis(self) -> tuple[FloatArray, FloatArray]:
        """(up, side) unit vectors spanning the rotor plane; blade angle 0 = up, 90 deg = side."""
        a = self.rotor_axis_ned
        world_up = np.array([0.0, 0.0, -1.0])
        up = world_up - np.dot(world_up, a) * a
        up /= np.linalg.norm(up)
        # Clockwise seen from the front (looking along -a): side = up x a ... right-hand check:
        side = np.cross(up, a)
        return up, side

    def skeleton(self, s_tower: int = 30, s_hub: int = 3, s_blade: int = 20) -> Skeleton:
        """The 6 points, 5 lines and the points sampled along each line (s^t, s^h, s^b per line)."""
        base = np.asarray(self.base_ned_m, dtype=np.float64)
        top = base + np.array([0.0, 0.0, -self.tower_height_m])
        yaw = np.radians(self.nacelle_yaw_deg)
        hub = top + self.hub_overhang_m * np.array([np.cos(yaw), np.sin(yaw), 0.0])
        hub = hub + np.array([0.0, 0.0, -self.hub_height_above_top_m])
        up, side = self.rotor_basis()
        tips = []
        for k in range(3):
            phi = np.radians(self.rotor_phase_deg + 120.0 * k)
            tips.append(hub + self.blade_length_m * (np.cos(phi) * up + np.sin(phi) * side))
        points = np.stack([base, top, hub, *tips])
        return Skeleton(points_ned_m=points, s_tower=s_tower, s_hub=s_hub, s_blade=s_blade)


@dataclass(frozen=True)
class Skeleton:
    """The paper's skeleton in world NED metres.

    ``points_ned_m`` (6, 3) in the order of :data:`POINT_NAMES`; lines in :data:`LINES`.
    """

    points_ned_m: FloatArray
    s_tower: int = 30
    s_hub: int = 3
    s_blade: int = 20

    def __post_init__(self) -> None:
        p = np.asarray(self.points_ned_m, dtype=np.float64)
        if p.shape != (6, 3):
            raise ValidationError(f"skeleton points must have shape (6, 3), got {p.shape}")
        require_finite("skeleton points", p)
        for name, s in (("s_tower", self.s_tower), ("s_hub", self.s_hub), ("s_blade", self.s_blade)):
            if not 0 <= s <= 1000:
                raise ValidationError(f"skeleton {name} must be within [0, 1000], got {s}")
        p.setflags(write=False)
        object.__setattr__(self, "points_ned_m", p)

    @property
    def point_classes(self) -> np.ndarray:
        return np.array([int(c) for c in POINT_CLASSES])

    @property
    def line_endpoints_ned_m(self) -> FloatArray:
        """(5, 2, 3) start and end of each line."""
        return np.stack([self.points_ned_m[[i, j]] for i, j in LINES])

    @property
    def line_classes(self) -> np.ndarray:
        return np.array([int(c) for c in LINE_CLASSES])

    def samples_per_line(self) -> tuple[int, ...]:
        counts = {LineClass.TOWER: self.s_tower, LineClass.TOWER_HUB: self.s_hub, LineClass.BLADE: self.s_blade}
        return tuple(counts[c] for c in LINE_CLASSES)

    def line_samples(self) -> tuple[FloatArray, np.ndarray, FloatArray]:
        """Points subdividing each line at regular intervals (interior points, ends excluded).

        Returns ``(points_ned_m (M, 3), line_index (M,), fraction (M,))`` where ``fraction`` is the
        position along the line from its start (0) to its end (1).
        """
        pts, idx, frac = [], [], []
        for li, ((i, j), s) in enumerate(zip(LINES, self.samples_per_line(), strict=True)):
            if s == 0:
                continue
            f = (np.arange(s) + 1.0) / (s + 1.0)
            a, b = self.points_ned_m[i], self.points_ned_m[j]
            pts.append(a[None, :] + f[:, None] * (b - a)[None, :])
            idx.append(np.full(s, li))
            frac.append(f)
        if not pts:
            return np.zeros((0, 3)), np.zeros(0, dtype=int), np.zeros(0)
        return np.concatenate(pts), np.concatenate(idx), np.concatenate(frac)
