"""The autopilot's EKF origin and where the turbine lies about it (pure: no I/O, no clock).

The app's world frame is the autopilot's local NED frame, whose (0, 0, 0) is the autopilot's **EKF origin**:
PX4 sets it at the first GNSS fix after boot (``vehicle_local_position.ref_lat/ref_lon/ref_alt``) and announces
it in MAVLink ``GPS_GLOBAL_ORIGIN`` (on request, and when it is set or changes: PX4's ``GPS_GLOBAL_ORIGIN``
stream sends only when the reference moved by more than 1e-7 deg, about 1.1 cm, or 1 mm in height). ArduPilot
likewise (``AP_AHRS::get_origin``, ``MSG_ORIGIN``). A turbine surveyed in latitude/longitude is placed in that
frame with pymap3d (:func:`companion.core.frames.geodetic_to_ned`), about the origin the autopilot reports, not
about a point typed in a config file.

:class:`TurbineSite` says how the turbine's base was given: ``base_geodetic`` (surveyed, the real-drone way) or
``base_ned_m`` in the local frame, which then refers to ``reference`` (the config's ``[home]`` if given) or, without
one, to the first origin the autopilot reports in this run (SITL's convention); either way a later origin change is
followed by re-expressing the same point about the new origin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.core.frames import GeodeticPoint, geodetic_to_ned, ned_to_geodetic
from companion.errors import ValidationError

#: Two reported origins closer than this (m) are the same origin. PX4 re-announces its origin when it moved by
#: 1e-7 deg (~1.1 cm) or 1 mm; GPS_GLOBAL_ORIGIN carries 1e-7 deg and 1 mm. 5 cm is ten rounding steps of the
#: message: no real origin reset is that small, and the rounding of one origin sent twice never reaches it.
SAME_ORIGIN_TOLERANCE_M = 0.05


@dataclass(frozen=True)
class OriginConfig:
    """``[origin]``: how the app follows the autopilot's EKF origin.

    - ``home_mismatch_warn_m``: a ``[home]`` in the config farther than this (m, 3D) from the origin the autopilot
      reports gives a warning (log + STATUSTEXT); the autopilot's origin is used either way. 5 m: PX4 sets its
      origin at the first GNSS fix after boot, whose error with a standard receiver is up to ~3-4 m (u-blox
      NEO-M9N: 1.5 m CEP, about 3.5 m at 95 %); a ``[home]`` copied from an earlier boot at the same pad is
      within that, one from another site or a typo is not.
    - ``request_interval_s``: the origin is asked for again this often (s) while it is known (PX4 announces a
      change only once, and one lost datagram would hide it), and every ``retry_interval_s`` while it is not.
    - ``confirm_after_reset``: after an EKF reset (ODOMETRY ``reset_counter``) or a link loss the app sends
      nothing until the autopilot has confirmed its origin again (PX4 bumps the reset counter when it resets its
      origin, and a reboot drops the link): at most one request's round trip without estimates.
    """

    home_mismatch_warn_m: float = 5.0
    request_interval_s: float = 10.0
    retry_interval_s: float = 1.0
    confirm_after_reset: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.home_mismatch_warn_m) and self.home_mismatch_warn_m > 0.0):
            raise ValidationError(f"origin home_mismatch_warn_m must be > 0 m, got {self.home_mismatch_warn_m}")
        for name in ("request_interval_s", "retry_interval_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.1 <= v <= 600.0):
                raise ValidationError(f"origin {name} must be within [0.1, 600] s, got {v}")


@dataclass(frozen=True)
class EkfOrigin:
    """One GPS_GLOBAL_ORIGIN: the point (latitude/longitude degrees, altitude m as the autopilot reports it: AMSL
    on PX4 and ArduPilot), its arrival on the app's clock (µs) and, where sent, the autopilot's boot time (µs) at
    which it set the origin (PX4: ``ref_timestamp``)."""

    point: GeodeticPoint
    time_usec: int
    set_at_autopilot_usec: int | None = None


def origin_offset_ned_m(origin: GeodeticPoint, other: GeodeticPoint) -> np.ndarray:
    """``other`` in the local NED frame about ``origin`` (m)."""
    return geodetic_to_ned(other, origin)


def origin_distance_m(a: GeodeticPoint, b: GeodeticPoint) -> float:
    """3D distance (m) between two origins."""
    return float(np.linalg.norm(origin_offset_ned_m(a, b)))


def same_origin(a: GeodeticPoint, b: GeodeticPoint, tol_m: float = SAME_ORIGIN_TOLERANCE_M) -> bool:
    """Whether two reported origins are one and the same (within the message's rounding, ``tol_m``)."""
    return origin_distance_m(a, b) <= tol_m


def reexpress_ned_m(pos_ned_m: np.ndarray | tuple[float, float, float], old: GeodeticPoint,
                    new: GeodeticPoint) -> np.ndarray:
    """A point given in the NED frame about ``old`` expressed in the NED frame about ``new`` (exact, WGS-84)."""
    return geodetic_to_ned(ned_to_geodetic(pos_ned_m, old), new)


@dataclass(frozen=True)
class TurbineSite:
    """Where the turbine's base is: ``base_geodetic`` (surveyed), or ``base_ned_m`` about ``reference`` (the config's
    ``[home]``) or, with ``reference`` None, about the first origin the autopilot reports this run."""

    base_geodetic: GeodeticPoint | None = None
    base_ned_m: tuple[float, float, float] | None = None
    reference: GeodeticPoint | None = None

    def __post_init__(self) -> None:
        if (self.base_geodetic is None) == (self.base_ned_m is None):
            raise ValidationError("a turbine site needs exactly one of base_geodetic and base_ned_m")

    @property
    def surveyed(self) -> bool:
        """The base is known independently of any origin (geodetic, or local about a given ``[home]``)."""
        return self.base_geodetic is not None or self.reference is not None

    def base_about(self, origin: GeodeticPoint, first_origin: GeodeticPoint | None = None) -> np.ndarray:
        """The base in the local NED frame about ``origin`` (m). ``first_origin``: the run's first reported origin,
        the frame of a ``base_ned_m`` given without ``reference`` (defaults to ``origin`` itself)."""
        if self.base_geodetic is not None:
            return geodetic_to_ned(self.base_geodetic, origin)
        assert self.base_ned_m is not None
        ref = self.reference if self.reference is not None else (first_origin or origin)
        base = np.asarray(self.base_ned_m, dtype=np.float64)
        if ref == origin:
            return base.copy()
        return reexpress_ned_m(base, ref, origin)
