"""The records the mock autopilot and its emulated EKF2 share: what the autopilot believes
(:class:`VehicleState`, :class:`Px4FlightMode`) and what it receives from the companion
(:class:`ReceivedEstimate`, :class:`ReceivedStatusText`).

They live here, below both :mod:`sitl.mock_autopilot` and :mod:`sitl.ekf_fusion`, so neither has to import
the other for them (``from sitl.mock_autopilot import VehicleState, ReceivedEstimate`` still works: the
mock imports them from here).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import TypeAlias

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.core.frames import quat_wxyz_from_rotation, quat_wxyz_normalized, rotation_from_euler_rpy
from companion.errors import ValidationError, require_finite

FloatArray: TypeAlias = NDArray[np.float64]


# ---- vehicle state ----------------------------------------------------------------------------
class Px4FlightMode(enum.Enum):
    """PX4 flight modes as (main_mode, sub_mode) of PX4's ``custom_mode`` union."""

    MANUAL = (1, 0)
    ALTCTL = (2, 0)
    POSCTL = (3, 0)
    HOLD = (4, 3)  # AUTO_LOITER
    TAKEOFF = (4, 2)
    MISSION = (4, 4)
    RTL = (4, 5)
    LAND = (4, 6)
    OFFBOARD = (6, 0)
    STABILIZED = (7, 0)

    @property
    def custom_mode(self) -> int:
        main, sub = self.value
        return (main << 16) | (sub << 24)


def _vec(x: ArrayLike, n: int, name: str) -> FloatArray:
    a = np.array(x, dtype=np.float64).reshape(-1)
    if a.shape != (n,):
        raise ValidationError(f"VehicleState.{name} must have {n} elements, got shape {a.shape}")
    require_finite(f"VehicleState.{name}", a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class VehicleState:
    """What the autopilot believes at one instant (arrays are converted to read-only float64).

    - ``pos_ned_m`` (3,), ``vel_ned_m_s`` (3,): local NED about home.
    - ``q_wxyz`` (4,): attitude of ``R_world_body`` (FRD -> NED).
    - ``ang_vel_frd_rad_s`` (3,): body rates (roll, pitch, yaw rate).
    - ``accel_frd_m_s2`` (3,): specific force as the accelerometer measures it (level and at rest:
      ``(0, 0, -9.81)``).
    """

    pos_ned_m: FloatArray
    vel_ned_m_s: FloatArray
    q_wxyz: FloatArray
    ang_vel_frd_rad_s: FloatArray = field(default_factory=lambda: np.zeros(3))
    accel_frd_m_s2: FloatArray = field(default_factory=lambda: np.array([0.0, 0.0, -9.80665]))
    armed: bool = False
    in_air: bool = False
    flight_mode: Px4FlightMode = Px4FlightMode.POSCTL

    def __post_init__(self) -> None:
        object.__setattr__(self, "pos_ned_m", _vec(self.pos_ned_m, 3, "pos_ned_m"))
        object.__setattr__(self, "vel_ned_m_s", _vec(self.vel_ned_m_s, 3, "vel_ned_m_s"))
        q = quat_wxyz_normalized(_vec(self.q_wxyz, 4, "q_wxyz"))
        q.setflags(write=False)
        object.__setattr__(self, "q_wxyz", q)
        object.__setattr__(self, "ang_vel_frd_rad_s", _vec(self.ang_vel_frd_rad_s, 3, "ang_vel_frd_rad_s"))
        object.__setattr__(self, "accel_frd_m_s2", _vec(self.accel_frd_m_s2, 3, "accel_frd_m_s2"))

    @staticmethod
    def coerce(obj: object) -> VehicleState:
        """This class from any object with the same attributes (e.g. ``sitl.flight.VehicleState``, which
        adds ``time_usec`` and has no ``flight_mode``: POSCTL is assumed then)."""
        if isinstance(obj, VehicleState):
            return obj
        try:
            return VehicleState(obj.pos_ned_m, obj.vel_ned_m_s, obj.q_wxyz,  # type: ignore[attr-defined]
                                obj.ang_vel_frd_rad_s, obj.accel_frd_m_s2,  # type: ignore[attr-defined]
                                bool(obj.armed), bool(obj.in_air),  # type: ignore[attr-defined]
                                getattr(obj, "flight_mode", Px4FlightMode.POSCTL))
        except AttributeError as exc:
            raise ValidationError(f"state_fn returned a {type(obj).__name__} without {exc.name!r}") from exc

    @staticmethod
    def hover(pos_ned_m: ArrayLike = (0.0, 0.0, -10.0), yaw_rad: float = 0.0) -> VehicleState:
        """Armed, in the air, level, still at ``pos_ned_m`` heading ``yaw_rad``."""
        R = rotation_from_euler_rpy(0.0, 0.0, yaw_rad)
        return VehicleState(np.asarray(pos_ned_m, float), np.zeros(3), quat_wxyz_from_rotation(R),
                            armed=True, in_air=True)


# ---- what the autopilot receives --------------------------------------------------------------
class EstimateMessage(enum.Enum):
    VISION_POSITION_ESTIMATE = "VISION_POSITION_ESTIMATE"
    ODOMETRY = "ODOMETRY"


@dataclass(frozen=True)
class ReceivedEstimate:
    """One external-vision message as it arrived.

    - ``arrival_time_usec``: the mock autopilot's clock (``clock()``) when it was read off the socket.
    - ``time_usec``: the message's own timestamp, as sent (the companion's clock).
    - ``synced_time_usec``: that timestamp mapped onto this mock's clock via TIMESYNC, or the arrival
      time while TIMESYNC has not converged (PX4 does the same).
    - ``frame``: ``"VISION_POSITION_ESTIMATE"`` has no frame field and PX4 reads it as local NED:
      ``"MAV_FRAME_LOCAL_NED"``; for ODOMETRY the name of its ``frame_id`` (``MAV_FRAME_MOCAP_NED``,
      ``MAV_FRAME_LOCAL_FRD`` ...). ``child_frame`` likewise (ODOMETRY only).
    - ``pos_m`` (x, y, z) in that frame; ``rpy_rad`` and ``q_wxyz`` both given (one converted from the
      other); ``covariance_21`` the pose covariance's upper triangle as received (first entry NaN
      when unknown); ``reset_counter``; ODOMETRY extras (velocities, quality, estimator type) else None.
    """

    arrival_time_usec: int
    message: EstimateMessage
    time_usec: int
    synced_time_usec: int
    frame: str
    pos_m: tuple[float, float, float]
    rpy_rad: tuple[float, float, float]
    q_wxyz: tuple[float, float, float, float]
    covariance_21: tuple[float, ...]
    reset_counter: int
    source_system: int
    source_component: int
    child_frame: str | None = None
    vel_m_s: tuple[float, float, float] | None = None
    ang_vel_rad_s: tuple[float, float, float] | None = None
    velocity_covariance_21: tuple[float, ...] | None = None
    quality_percent: int | None = None
    estimator_type: int | None = None

    @property
    def covariance_known(self) -> bool:
        return len(self.covariance_21) == 21 and math.isfinite(self.covariance_21[0])

    def covariance_6x6(self) -> FloatArray | None:
        """Symmetric 6x6 (x, y, z, roll, pitch, yaw) from the upper triangle, or None if unknown."""
        if not self.covariance_known:
            return None
        C = np.zeros((6, 6))
        C[np.triu_indices(6)] = self.covariance_21
        return C + np.triu(C, 1).T


@dataclass(frozen=True)
class ReceivedStatusText:
    arrival_time_usec: int
    severity: int
    text: str
    source_system: int
    source_component: int


__all__ = ["EstimateMessage", "FloatArray", "Px4FlightMode", "ReceivedEstimate", "ReceivedStatusText", "VehicleState"]
