"""The GPS/IMU error model: what the autopilot (its EKF's output) reports, given the ground truth.

Telemetry = ground truth + errors, each a pure function of time (every random process is pre-sampled on
a fixed time grid from the seed, or drawn as a list of events, and evaluated in closed form), so a live run
and an offline run of the same scenario and seed see identical telemetry whatever times they query.
Every part has its own key (all in :class:`ErrorConfig`, the ``[errors]`` table of a scenario); a
:data:`PROFILES` entry sets them together (``benign``, ``realistic``, ``rtk``, ``harsh``).

The parts of today's ``benign`` model (the defaults of :class:`ErrorConfig`):

- **Position drift**: an integrated random walk in NED (a random velocity bias, integrated), starting at 0
  and scaled so its magnitude is exactly ``position_drift_m`` at ``drift_reach_s`` (direction and shape from
  the seed); vertical wander weighted by ``vertical_drift_ratio``. Cubic interpolation on a ``DRIFT_STEP_S``
  grid; the reported velocity includes the drift's rate. (This is the shape the graph's drift-rate factor
  assumes; a real EKF's error is better described by the parts below.)
- **Heading drift**: the same kind of process on yaw (a gyro bias, integrated), ``heading_drift_deg`` in
  magnitude at ``drift_reach_s``; roll/pitch drift likewise, ``tilt_drift_deg`` (accelerometer-levelled,
  so small). Applied in the world frame: ``R_tel = R_drift R_true``.
- **Output noise** on position (``gps_noise_m`` standard deviation per NED axis) and velocity
  (``vel_noise_m_s``), new values at ``gps_rate_hz``, blended between samples with variance-preserving
  weights. ``benign`` puts 0.4 m of GNSS-like noise here, which a real EKF would have smoothed away; the
  other profiles put the EKF output's centimetre-level jitter here and the raw GNSS noise on GPS_RAW_INT
  only (``raw_gnss_noise_m``, :meth:`ErrorModel.gnss_at`).
- **IMU noise**: white noise on the body rates and the specific force, new values at ``imu_rate_hz``
  (held between), and a tiny white attitude noise (``attitude_noise_deg``).

The parts of a real GNSS/INS (all off by default; the figures they stand for are at each key):

- **Origin offset** (``origin_offset_h_m``, ``origin_offset_v_m``, 1 sigma per axis): PX4 EKF2 sets the
  local frame's origin at the first good GNSS fix (``EKF2_REQ_EPH`` 3 m, ``EKF2_REQ_EPV`` 5 m gate it), so
  that fix's error is in every position for the whole flight. A standard single-frequency receiver (u-blox
  NEO-M8N: 2.5 m CEP; NEO-M9N: 1.5 m CEP horizontal, vertical ~2x) leaves 1-3 m horizontal and 1-5 m
  vertical; RTK (u-blox ZED-F9P: 0.01 m + 1 ppm CEP) 2-5 cm. Constant, present from take-off.
- **Wander** (``wander_h_m``, ``wander_v_m``, ``wander_tau_s``): the GNSS error's slow change (satellite
  geometry, ionosphere, multipath) as a first-order Gauss-Markov process per axis, stationary (already
  present at take-off), time constant tens of seconds to minutes (u-blox and NovAtel characterise single-
  point position error correlation times of 30 s to several minutes). Heading likewise
  (``heading_offset_deg`` constant + ``heading_wander_deg`` / ``heading_wander_tau_s``: a compass heading
  is good to 1-3 deg after PX4's calibration).
- **Magnetic interference near the tower** (``mag_interference_deg``, ``mag_interference_range_m``): a
  steel tower bends the Earth's field; the heading error grows as the drone closes in, a few degrees within
  ~20 m: ``mag_interference_deg / (1 + (d / range)^3)`` (a dipole's field falls with d^3) with d the
  distance to the tower's axis segment, its sign from the seed. Needs the tower (``ErrorModel(tower=...)``).
- **Position steps** (``step_rate_per_min``, ``step_min_m``..``step_max_m``, ``step_rise_s``): multipath
  next to the tower and satellites lost or gained shift the GNSS solution by 0.5-3 m; the EKF follows
  within about a second (``step_rise_s``, its GNSS innovation gain with ``EKF2_GPS_P_NOISE`` 0.5 m) and the
  shift then fades with the wander's time constant. Horizontal, random direction, Poisson in time.
- **EKF resets** (``pos_reset_rate_per_min``/``pos_reset_m``, ``yaw_reset_rate_per_min``/``yaw_reset_deg``):
  instant jumps of the output (PX4's multi-EKF selector switching lanes, a yaw realignment to the
  magnetometer), each incrementing the reset counters the autopilot reports (``vehicle_local_position``
  ``xy_reset_counter`` / ``heading_reset_counter``; MAVLink ODOMETRY ``reset_counter``: their sum here,
  mod 256), see :meth:`ErrorModel.status_at`. The jump fades with the wander's time constant.
- **GNSS outages** (``outage_rate_per_min``, ``outage_s``, ``outage_drift_m_s2``): the receiver loses its
  fix (GPS_RAW_INT ``fix_type`` 0, :meth:`ErrorModel.gnss_at`) and the EKF dead-reckons: the horizontal
  error grows as ``0.5 a t^2`` with ``a`` the accelerometer/tilt error (0.05 m/s^2 is a 0.3 deg tilt
  error). PX4 gives up dead reckoning after ``EKF2_NOAID_TOUT`` (5 s), so outages are short. When the fix
  returns the EKF resets its position to the GNSS (a position reset, counter incremented).
- **Turbine survey error** (``survey_h_m``, ``survey_v_m``, ``survey_yaw_deg``): the turbine's geodetic
  position and height are known to +-1-2 m (a standard GNSS survey or the operator's coordinate list), its
  nacelle yaw to a few degrees (SCADA; it turns with the wind). Not a telemetry error: the companion config
  gets the surveyed turbine (:meth:`ErrorModel.survey`, ``Scenario.surveyed_turbine``), the renderer the
  true one. The rotor phase is still given exactly (an unknown phase is left to a later issue).
- ``receiver`` (``standard`` | ``rtk``): the receiver class a user knows from the hardware; the only thing
  ``sitl`` tells the companion about the telemetry's accuracy (``sitl.companion_config``).
- ``survey`` (``exact`` | ``standard``): how the turbine description was made, as its user knows: ``exact`` (the
  ``benign`` world: the description is the turbine) or ``standard`` (a GNSS survey or a coordinate list, the
  nacelle's yaw from SCADA); the only thing ``sitl`` tells the companion about the survey's accuracy
  (``[graph] nacelle_yaw_sigma_deg``, ``sitl.companion_config``).

Beyond the grid's horizon (``horizon_s``, default twice ``drift_reach_s`` plus a minute) the processes hold
their last value and the white noises repeat from the start of the grid.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, fields, replace

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.signal import lfilter

from companion.core.frames import FloatArray
from companion.errors import ValidationError, require_finite
from sitl.flight import CubicEval, TrajectorySamples, VehicleState

log = logging.getLogger(__name__)

DRIFT_STEP_S = 0.5
_USEC = 1_000_000
#: How closely the EKF's output follows the GNSS solution's slow error (s): PX4 EKF2 fuses GNSS at 5-10 Hz
#: with ``EKF2_GPS_P_NOISE`` 0.5 m against a process noise that lets the position follow within ~1-2 s.
EKF_GNSS_LAG_S = 2.0
#: The receiver classes a scenario may declare (``sitl.companion_config`` maps each to datasheet sigmas).
RECEIVERS = ("standard", "rtk")
#: GPS_RAW_INT ``fix_type`` (MAVLink GPS_FIX_TYPE) each receiver class reports with a fix: 3 (3D fix) for a
#: single-frequency receiver, 6 (RTK fixed) for an RTK receiver with corrections (this model's ``rtk`` error
#: is its fixed solution's; outages report 0, ``gnss_at``).
RECEIVER_FIX_TYPE = {"standard": 3, "rtk": 6}
#: The turbine survey classes a scenario may declare (``sitl.companion_config`` maps each to a nacelle yaw sigma).
SURVEYS = ("exact", "standard")


@dataclass(frozen=True)
class ErrorConfig:
    """Sizes of the GPS/IMU errors (metres, degrees, seconds; noises and offsets are 1-sigma per axis).

    The defaults are the ``benign`` profile (the model before issue 19); see the module docstring for what
    each key stands for and :data:`PROFILES` for the other profiles.
    """

    position_drift_m: float = 2.5
    heading_drift_deg: float = 2.5
    tilt_drift_deg: float = 0.3
    drift_reach_s: float = 90.0
    vertical_drift_ratio: float = 0.5
    gps_noise_m: float = 0.4
    gps_rate_hz: float = 5.0
    vel_noise_m_s: float = 0.05
    attitude_noise_deg: float = 0.02
    gyro_noise_rad_s: float = 0.002
    accel_noise_m_s2: float = 0.03
    imu_rate_hz: float = 250.0
    horizon_s: float | None = None
    # ---- a real GNSS/INS (off in benign) ----
    receiver: str = "standard"
    survey: str = "exact"
    raw_gnss_noise_m: float = 0.0
    origin_offset_h_m: float = 0.0
    origin_offset_v_m: float = 0.0
    wander_h_m: float = 0.0
    wander_v_m: float = 0.0
    wander_tau_s: float = 60.0
    heading_offset_deg: float = 0.0
    heading_wander_deg: float = 0.0
    heading_wander_tau_s: float = 120.0
    mag_interference_deg: float = 0.0
    mag_interference_range_m: float = 20.0
    step_rate_per_min: float = 0.0
    step_min_m: float = 0.5
    step_max_m: float = 3.0
    step_rise_s: float = 1.0
    pos_reset_rate_per_min: float = 0.0
    pos_reset_m: float = 1.0
    yaw_reset_rate_per_min: float = 0.0
    yaw_reset_deg: float = 2.0
    outage_rate_per_min: float = 0.0
    outage_s: float = 3.0
    outage_drift_m_s2: float = 0.05
    survey_h_m: float = 0.0
    survey_v_m: float = 0.0
    survey_yaw_deg: float = 0.0

    def __post_init__(self) -> None:
        names = [f.name for f in fields(self) if f.name not in ("horizon_s", "receiver", "survey")]
        require_finite("error model", [getattr(self, n) for n in names])
        checks = [
            ("position_drift_m", 0.0, 1000.0),
            ("heading_drift_deg", 0.0, 180.0),
            ("tilt_drift_deg", 0.0, 45.0),
            ("drift_reach_s", 1.0, 86400.0),
            ("vertical_drift_ratio", 0.0, 10.0),
            ("gps_noise_m", 0.0, 100.0),
            ("gps_rate_hz", 0.1, 100.0),
            ("vel_noise_m_s", 0.0, 10.0),
            ("attitude_noise_deg", 0.0, 10.0),
            ("gyro_noise_rad_s", 0.0, 10.0),
            ("accel_noise_m_s2", 0.0, 50.0),
            ("imu_rate_hz", 1.0, 2000.0),
            ("raw_gnss_noise_m", 0.0, 100.0),
            ("origin_offset_h_m", 0.0, 100.0),
            ("origin_offset_v_m", 0.0, 100.0),
            ("wander_h_m", 0.0, 100.0),
            ("wander_v_m", 0.0, 100.0),
            ("wander_tau_s", 1.0, 86400.0),
            ("heading_offset_deg", 0.0, 45.0),
            ("heading_wander_deg", 0.0, 45.0),
            ("heading_wander_tau_s", 1.0, 86400.0),
            ("mag_interference_deg", 0.0, 45.0),
            ("mag_interference_range_m", 0.1, 1000.0),
            ("step_rate_per_min", 0.0, 60.0),
            ("step_min_m", 0.0, 100.0),
            ("step_max_m", 0.0, 100.0),
            ("step_rise_s", 0.0, 60.0),
            ("pos_reset_rate_per_min", 0.0, 60.0),
            ("pos_reset_m", 0.0, 100.0),
            ("yaw_reset_rate_per_min", 0.0, 60.0),
            ("yaw_reset_deg", 0.0, 90.0),
            ("outage_rate_per_min", 0.0, 60.0),
            ("outage_s", 0.1, 60.0),
            ("outage_drift_m_s2", 0.0, 10.0),
            ("survey_h_m", 0.0, 100.0),
            ("survey_v_m", 0.0, 100.0),
            ("survey_yaw_deg", 0.0, 45.0),
        ]
        for name, lo, hi in checks:
            v = getattr(self, name)
            if not lo <= v <= hi:
                raise ValidationError(f"error model {name} must be within [{lo}, {hi}], got {v}")
        if self.step_min_m > self.step_max_m:
            raise ValidationError(
                f"error model step_min_m ({self.step_min_m}) must not exceed step_max_m ({self.step_max_m})"
            )
        if self.receiver not in RECEIVERS:
            raise ValidationError(f"error model receiver must be one of {', '.join(RECEIVERS)}, got {self.receiver!r}")
        if self.survey not in SURVEYS:
            raise ValidationError(f"error model survey must be one of {', '.join(SURVEYS)}, got {self.survey!r}")
        if self.horizon_s is not None:
            require_finite("error model horizon_s", self.horizon_s)
            if not self.drift_reach_s <= self.horizon_s <= 7 * 86400.0:
                raise ValidationError(
                    f"error model horizon_s must be within [drift_reach_s, 604800], got {self.horizon_s}"
                )

    @property
    def horizon(self) -> float:
        return self.horizon_s if self.horizon_s is not None else 2.0 * self.drift_reach_s + 60.0


#: The error profiles: the :class:`ErrorConfig` keys each sets (the rest keep the defaults = ``benign``).
#: ``realistic``: a standard single-frequency GNSS (u-blox M8N/M9N class) and a PX4 EKF2 with a compass,
#: the figures of the module docstring. ``rtk``: the same autopilot with an RTK receiver (ZED-F9P class) and
#: an RTK-surveyed turbine; the heading is still the compass's. ``harsh``: about twice the realistic sizes,
#: with frequent steps, resets and outages (the app must cope when the truth is 2x worse than specified).
_REAL_GNSS_INS: dict[str, object] = {
    "position_drift_m": 0.0,  # no integrated random walk: the GNSS bounds the error
    "heading_drift_deg": 0.0,
    "tilt_drift_deg": 0.2,  # EKF2 levelled by the accelerometers: a few tenths of a degree
    "gps_noise_m": 0.02,  # EKF2 output predictor: cm-level jitter on the 30-250 Hz output
    "vel_noise_m_s": 0.03,
    "raw_gnss_noise_m": 0.5,  # u-blox M9N single-point solution epoch to epoch, per axis
    "origin_offset_h_m": 1.2,  # 1.5 m CEP = 1.27 m per axis
    "origin_offset_v_m": 2.0,
    "wander_h_m": 0.6,
    "wander_v_m": 0.9,
    "wander_tau_s": 60.0,
    "heading_offset_deg": 1.5,
    "heading_wander_deg": 0.8,
    "heading_wander_tau_s": 120.0,
    "mag_interference_deg": 3.0,
    "mag_interference_range_m": 20.0,
    "step_rate_per_min": 0.5,
    "step_min_m": 0.5,
    "step_max_m": 2.0,
    "pos_reset_rate_per_min": 0.2,
    "pos_reset_m": 1.0,
    "yaw_reset_rate_per_min": 0.2,
    "yaw_reset_deg": 2.0,
    "outage_rate_per_min": 0.3,
    "outage_s": 3.0,
    "outage_drift_m_s2": 0.05,
    "survey": "standard",
    "survey_h_m": 1.0,
    "survey_v_m": 1.0,
    "survey_yaw_deg": 2.0,
}
PROFILES: dict[str, dict[str, object]] = {
    "benign": {},
    "realistic": dict(_REAL_GNSS_INS),
    "rtk": {
        **_REAL_GNSS_INS,
        "receiver": "rtk",
        "raw_gnss_noise_m": 0.01,  # ZED-F9P RTK fixed: 0.01 m + 1 ppm CEP
        "origin_offset_h_m": 0.03,
        "origin_offset_v_m": 0.04,
        "wander_h_m": 0.01,
        "wander_v_m": 0.015,
        "gps_noise_m": 0.005,
        "vel_noise_m_s": 0.02,
        "step_rate_per_min": 0.0,
        "pos_reset_rate_per_min": 0.0,
        "outage_rate_per_min": 0.0,
        "survey_h_m": 0.03,  # the turbine surveyed with RTK too
        "survey_v_m": 0.05,
    },
    "harsh": {
        **_REAL_GNSS_INS,
        "raw_gnss_noise_m": 1.0,
        "origin_offset_h_m": 2.4,
        "origin_offset_v_m": 4.0,
        "wander_h_m": 1.2,
        "wander_v_m": 1.8,
        "wander_tau_s": 40.0,
        "heading_offset_deg": 3.0,
        "heading_wander_deg": 1.6,
        "mag_interference_deg": 6.0,
        "step_rate_per_min": 1.5,
        "step_min_m": 1.0,
        "step_max_m": 3.0,
        "pos_reset_rate_per_min": 1.0,
        "pos_reset_m": 2.0,
        "yaw_reset_rate_per_min": 1.0,
        "yaw_reset_deg": 4.0,
        "outage_rate_per_min": 1.0,
        "outage_s": 5.0,
        "outage_drift_m_s2": 0.15,
        "survey_h_m": 2.0,
        "survey_v_m": 2.0,
        "survey_yaw_deg": 4.0,
    },
}


def profile_config(profile: str, **overrides: object) -> ErrorConfig:
    """The :class:`ErrorConfig` of ``profile`` with ``overrides`` (keys of :class:`ErrorConfig`) on top."""
    if profile not in PROFILES:
        raise ValidationError(f"unknown error profile {profile!r} (one of {', '.join(PROFILES)})")
    return replace(ErrorConfig(), **{**PROFILES[profile], **overrides})  # type: ignore[arg-type]


def _integrated_random_walk(rng: np.random.Generator, n: int, dims: int) -> FloatArray:
    """(n, dims) integrated random walk on a unit grid, 0 with zero rate at index 0."""
    v = np.cumsum(rng.standard_normal((n, dims)), axis=0)
    v -= v[0]
    p = np.cumsum(v, axis=0)
    return p - p[0]


def _gauss_markov(
    rng: np.random.Generator, n: int, dims: int, step_s: float, tau_s: float, lag_s: float = 0.0
) -> FloatArray:
    """(n, dims) stationary first-order Gauss-Markov process of unit variance on a ``step_s`` grid:
    ``x[k+1] = a x[k] + sqrt(1 - a^2) w[k]``, ``a = exp(-step_s / tau_s)``, ``x[0] ~ N(0, 1)``.

    ``lag_s`` > 0: then passed through a first-order lag of that time constant (the EKF following the GNSS,
    see :data:`EKF_GNSS_LAG_S`) and rescaled to unit variance (a lagged GM has ``tau / (tau + lag)`` of it), so
    the output is smooth and its rate finite, as an EKF's is."""
    a = float(np.exp(-step_s / tau_s))
    w = rng.standard_normal((n, dims))
    w[1:] *= np.sqrt(1.0 - a * a)
    x = lfilter([1.0], [1.0, -a], w, axis=0)
    if lag_s > 0.0:
        b = float(np.exp(-step_s / lag_s))
        x = lfilter([1.0 - b], [1.0, -b], x, axis=0, zi=b * x[:1])[0] * np.sqrt((tau_s + lag_s) / tau_s)
    return np.asarray(x)


def _scaled_to(p: FloatArray, i_ref: int, magnitude: float, weights: FloatArray | None = None) -> FloatArray:
    """Scale a process so that ``|p[i_ref]|`` (optionally weighted per axis) equals ``magnitude``."""
    if weights is not None:
        p = p * weights[None, :]
    n = float(np.linalg.norm(p[i_ref]))
    if magnitude == 0.0 or n < 1e-12:
        return np.zeros_like(p)
    return p * (magnitude / n)


def _poisson_times(rng: np.random.Generator, rate_per_min: float, horizon_s: float) -> FloatArray:
    """Event times of a Poisson process on ``(0, horizon_s)``."""
    if rate_per_min <= 0.0:
        return np.zeros(0)
    mean_gap = 60.0 / rate_per_min
    gaps = rng.exponential(mean_gap, size=int(horizon_s / mean_gap * 3) + 10)
    t = np.cumsum(gaps)
    return t[t < horizon_s]


def _unit_horizontal(rng: np.random.Generator, n: int) -> FloatArray:
    a = rng.uniform(0.0, 2.0 * np.pi, n)
    return np.stack([np.cos(a), np.sin(a), np.zeros(n)], axis=1)


class _WhiteNoise:
    """Unit-free white noise sampled at ``rate_hz``; ``blend`` = variance-preserving interpolation, else hold."""

    def __init__(self, rng: np.random.Generator, horizon_s: float, rate_hz: float, dims: int, blend: bool) -> None:
        self.rate = rate_hz
        self.n = int(np.ceil(horizon_s * rate_hz)) + 2
        self.values = rng.standard_normal((self.n, dims))
        self.blend = blend

    def __call__(self, t_s: FloatArray) -> FloatArray:
        x = t_s * self.rate
        i = np.floor(x).astype(np.int64)
        if not self.blend:
            return self.values[np.mod(i, self.n)]
        f = (x - i)[:, None]
        w0, w1 = np.cos(0.5 * np.pi * f), np.sin(0.5 * np.pi * f)  # w0^2 + w1^2 = 1
        return w0 * self.values[np.mod(i, self.n)] + w1 * self.values[np.mod(i + 1, self.n)]


def _quat_from_rotvec(rv: FloatArray) -> FloatArray:
    """(N, 4) w, x, y, z of (N, 3) rotation vectors."""
    ang = np.linalg.norm(rv, axis=1)
    half = 0.5 * ang
    # sin(half)/ang with its limit 1/2 at 0
    k = np.where(ang > 1e-12, np.sin(half) / np.maximum(ang, 1e-300), 0.5 - ang**2 / 48.0)
    return np.concatenate([np.cos(half)[:, None], rv * k[:, None]], axis=1)


def _quat_mul(a: FloatArray, b: FloatArray) -> FloatArray:
    """Hamilton product of (N, 4) w, x, y, z quaternions."""
    aw, ax, ay, az = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
    bw, bx, by, bz = b[:, 0], b[:, 1], b[:, 2], b[:, 3]
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=1,
    )


@dataclass(frozen=True)
class TelemetryError:
    """The errors at N times (world NED; m, rad).

    ``drift_ned_m``: the integrated-random-walk drift; ``heading_drift_rad``: its heading part;
    ``position_error_ned_m``: the total position error of the EKF output (every part, output noise included);
    ``gnss_error_ned_m``: the GNSS solution's error (origin offset, wander, steps; no raw noise);
    ``heading_error_rad``: the total heading error (the tower's interference only where positions were
    given); ``outage``: the GNSS has no fix.
    """

    drift_ned_m: FloatArray
    heading_drift_rad: FloatArray
    position_error_ned_m: FloatArray
    gnss_error_ned_m: FloatArray | None = None
    heading_error_rad: FloatArray | None = None
    outage: np.ndarray | None = None


@dataclass(frozen=True)
class EkfStatus:
    """What the autopilot reports about its estimator at a time, beyond the state (for the mock autopilot).

    ``xy_reset_counter`` / ``heading_reset_counter``: PX4 ``vehicle_local_position`` counters (position
    resets: lane switches and the resets after GNSS outages; heading resets); ``reset_counter`` their sum
    mod 256 (MAVLink ODOMETRY ``reset_counter``). ``last_*_delta``: the jump of the last reset (PX4
    ``delta_xy`` / ``delta_heading``). ``gnss_fix``: False during an outage (GPS_RAW_INT ``fix_type`` 0).
    """

    time_usec: int
    xy_reset_counter: int
    heading_reset_counter: int
    reset_counter: int
    last_xy_reset_delta_ned_m: tuple[float, float, float]
    last_heading_reset_delta_rad: float
    gnss_fix: bool


@dataclass(frozen=True)
class GnssSample:
    """The raw GNSS solution (GPS_RAW_INT): position in the local NED frame (m), velocity, fix, and the
    ``fix_type`` the receiver reports (GPS_FIX_TYPE): 0 in an outage, else 3 (3D fix) for the ``standard``
    class and 6 (RTK fixed) for ``rtk`` (:data:`RECEIVER_FIX_TYPE`)."""

    time_usec: int
    pos_ned_m: FloatArray
    vel_ned_m_s: FloatArray
    fix: bool
    fix_type: int = 3


@dataclass(frozen=True)
class TurbineSurveyError:
    """How far the surveyed turbine is from the true one: base position (NED m) and nacelle yaw (deg)."""

    base_ned_m: tuple[float, float, float]
    nacelle_yaw_deg: float


class _Events:
    """Jumps in time (steps ramped over ``rise_s``, resets instant) fading with ``tau_s``, in closed form."""

    def __init__(self, times_s: FloatArray, deltas: FloatArray, rise_s: float, tau_s: float, dims: int) -> None:
        self.t = np.asarray(times_s, dtype=np.float64)
        self.d = np.asarray(deltas, dtype=np.float64).reshape(len(self.t), dims)
        self.rise, self.tau = rise_s, tau_s

    def __call__(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(value, rate) at the times, (N, dims) each."""
        dims = self.d.shape[1]
        out = np.zeros((len(t_s), dims))
        rate = np.zeros((len(t_s), dims))
        for te, d in zip(self.t, self.d, strict=True):
            dt = t_s - te
            on = dt >= 0.0
            if not on.any():
                continue
            if self.rise > 0:
                r = np.clip(dt / self.rise, 0.0, 1.0)
                ramp = 0.5 - 0.5 * np.cos(np.pi * r)  # smooth 0 -> 1
                dramp = np.where((r > 0) & (r < 1), 0.5 * np.pi / self.rise * np.sin(np.pi * r), 0.0)
            else:
                ramp, dramp = on.astype(np.float64), np.zeros_like(dt)
            fade = np.exp(-np.maximum(dt, 0.0) / self.tau)
            g = np.where(on, ramp * fade, 0.0)
            dg = np.where(on, dramp * fade - ramp * fade / self.tau, 0.0)
            out += g[:, None] * d[None, :]
            rate += dg[:, None] * d[None, :]
        return out, rate

    def count(self, t_s: FloatArray) -> np.ndarray:
        return np.searchsorted(self.t, t_s, side="right")


class ErrorModel:
    """Corrupts ground truth into telemetry, deterministically for ``seed`` (see the module docstring).

    ``tower``: ``(base_ned_m, height_m)`` of the true tower, for the magnetic interference near it (None:
    no interference whatever ``mag_interference_deg`` says).
    """

    def __init__(
        self,
        config: ErrorConfig | None = None,
        seed: int = 0,
        tower: tuple[tuple[float, float, float], float] | None = None,
    ) -> None:
        self.config = c = config or ErrorConfig()
        self.seed = int(seed)
        self.tower = tower
        horizon = c.horizon
        n = int(np.ceil(horizon / DRIFT_STEP_S)) + 1
        t_grid = np.arange(n) * DRIFT_STEP_S
        i_ref = int(round(c.drift_reach_s / DRIFT_STEP_S))

        def rng(k: int) -> np.random.Generator:  # one independent stream per process
            return np.random.default_rng([self.seed, k])

        weights = np.array([1.0, 1.0, c.vertical_drift_ratio])
        pos = _scaled_to(_integrated_random_walk(rng(1), n, 3), i_ref, c.position_drift_m, weights)
        yaw = _scaled_to(_integrated_random_walk(rng(2), n, 1), i_ref, np.radians(c.heading_drift_deg))
        tilt = _scaled_to(_integrated_random_walk(rng(3), n, 2), i_ref, np.radians(c.tilt_drift_deg))
        self._t_end = float(t_grid[-1])
        self._drift = CubicEval(CubicSpline(t_grid, pos, axis=0, bc_type="clamped"))
        # attitude drift as a rotation vector in the world frame: (about north, about east, about down = yaw)
        self._att = CubicEval(CubicSpline(t_grid, np.concatenate([tilt, yaw], axis=1), axis=0, bc_type="clamped"))
        self._gps = _WhiteNoise(rng(4), horizon, c.gps_rate_hz, 3, blend=True)
        self._vel = _WhiteNoise(rng(5), horizon, c.gps_rate_hz, 3, blend=True)
        self._att_noise = _WhiteNoise(rng(6), horizon, c.imu_rate_hz, 3, blend=False)
        self._gyro = _WhiteNoise(rng(7), horizon, c.imu_rate_hz, 3, blend=False)
        self._accel = _WhiteNoise(rng(8), horizon, c.imu_rate_hz, 3, blend=False)
        # ---- a real GNSS/INS ----
        hv = np.array([c.origin_offset_h_m, c.origin_offset_h_m, c.origin_offset_v_m])
        self.origin_offset_ned_m: FloatArray = rng(16).standard_normal(3) * hv
        wsig = np.array([c.wander_h_m, c.wander_h_m, c.wander_v_m])
        self._wander = CubicEval(
            CubicSpline(
                t_grid, _gauss_markov(rng(17), n, 3, DRIFT_STEP_S, c.wander_tau_s, EKF_GNSS_LAG_S) * wsig, axis=0
            )
        )
        hw = _gauss_markov(rng(18), n, 1, DRIFT_STEP_S, c.heading_wander_tau_s, EKF_GNSS_LAG_S) * np.radians(
            c.heading_wander_deg
        )
        self._heading_wander = CubicEval(CubicSpline(t_grid, hw, axis=0))
        self.heading_offset_rad = float(rng(19).standard_normal()) * np.radians(c.heading_offset_deg)
        self._mag_sign = 1.0 if rng(20).uniform() < 0.5 else -1.0
        r = rng(10)
        t_steps = _poisson_times(r, c.step_rate_per_min, horizon)
        mags = r.uniform(c.step_min_m, c.step_max_m, len(t_steps))
        self._steps = _Events(
            t_steps, _unit_horizontal(r, len(t_steps)) * mags[:, None], c.step_rise_s, c.wander_tau_s, 3
        )
        r = rng(12)
        t_pr = _poisson_times(r, c.pos_reset_rate_per_min, horizon)
        self._pos_resets = _Events(t_pr, _unit_horizontal(r, len(t_pr)) * c.pos_reset_m, 0.0, c.wander_tau_s, 3)
        r = rng(13)
        t_yr = _poisson_times(r, c.yaw_reset_rate_per_min, horizon)
        signs = np.where(r.uniform(size=len(t_yr)) < 0.5, -1.0, 1.0)
        self._yaw_resets = _Events(t_yr, signs * np.radians(c.yaw_reset_deg), 0.0, c.heading_wander_tau_s, 1)
        r = rng(14)
        starts: list[float] = []
        for ts in _poisson_times(r, c.outage_rate_per_min, horizon):
            if not starts or ts > starts[-1] + c.outage_s + 1.0:
                starts.append(float(ts))
        self._outage_start = np.array(starts)
        self._outage_end = self._outage_start + c.outage_s
        self._outage_accel = _unit_horizontal(rng(15), len(starts)) * c.outage_drift_m_s2
        self._raw = _WhiteNoise(rng(22), horizon, c.gps_rate_hz, 3, blend=False)
        # every reset, in time order: (time, position delta, heading delta)
        resets: list[tuple[float, FloatArray | None, float | None]] = [
            (float(t), d, None) for t, d in zip(self._pos_resets.t, self._pos_resets.d, strict=True)
        ]
        resets += [
            (float(te), -0.5 * a * c.outage_s**2, None)
            for te, a in zip(self._outage_end, self._outage_accel, strict=True)
        ]
        resets += [(float(t), None, float(d[0])) for t, d in zip(self._yaw_resets.t, self._yaw_resets.d, strict=True)]
        self._resets = sorted(resets, key=lambda x: x[0])

    # ---- the error processes ---------------------------------------------------------------------
    @property
    def outages_s(self) -> list[tuple[float, float]]:
        """The GNSS outages, (start, end) in seconds of flight."""
        return [(float(a), float(b)) for a, b in zip(self._outage_start, self._outage_end, strict=True)]

    @property
    def steps(self) -> list[tuple[float, tuple[float, float, float]]]:
        """The position steps: (time s, NED shift m)."""
        return [
            (float(t), (float(d[0]), float(d[1]), float(d[2])))
            for t, d in zip(self._steps.t, self._steps.d, strict=True)
        ]

    @property
    def resets(self) -> list[tuple[float, tuple[float, float, float], float]]:
        """Every EKF reset in time order: (time s, position jump NED m, heading jump rad)."""
        return [
            (t, (0.0, 0.0, 0.0) if d is None else (float(d[0]), float(d[1]), float(d[2])), h or 0.0)
            for t, d, h in self._resets
        ]

    def _outage_terms(self, t: FloatArray) -> tuple[FloatArray, FloatArray, np.ndarray]:
        """Dead-reckoning drift, its rate, and the in-outage mask at the times."""
        pos = np.zeros((len(t), 3))
        vel = np.zeros((len(t), 3))
        inside = np.zeros(len(t), dtype=bool)
        for ts, te, a in zip(self._outage_start, self._outage_end, self._outage_accel, strict=True):
            m = (t >= ts) & (t < te)
            dt = (t[m] - ts)[:, None]
            pos[m] += 0.5 * a[None, :] * dt**2
            vel[m] += a[None, :] * dt
            inside |= m
        return pos, vel, inside

    def _gnss_terms(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The GNSS solution's error (origin offset + wander + steps) and its rate."""
        w, wr, _ = self._wander(t)
        s, sr = self._steps(t)
        return self.origin_offset_ned_m[None, :] + w + s, np.where(self._on_grid(t)[:, None], wr, 0.0) + sr

    def _on_grid(self, t: FloatArray) -> np.ndarray:
        return (t >= 0.0) & (t <= self._t_end)

    def _mag_rad(self, pos_ned_m: FloatArray | None) -> FloatArray | float:
        c = self.config
        if pos_ned_m is None or self.tower is None or c.mag_interference_deg == 0.0:
            return 0.0
        base, height = np.asarray(self.tower[0], dtype=np.float64), float(self.tower[1])
        d_h = np.linalg.norm(pos_ned_m[:, :2] - base[None, :2], axis=1)
        up = base[2] - pos_ned_m[:, 2]  # height above the tower base
        d_v = np.maximum(0.0, np.maximum(-up, up - height))
        d = np.hypot(d_h, d_v)
        return self._mag_sign * np.radians(c.mag_interference_deg) / (1.0 + (d / c.mag_interference_range_m) ** 3)

    def _heading_terms(self, t: FloatArray, pos_ned_m: FloatArray | None) -> FloatArray:
        """Heading error beyond the benign random-walk drift: offset, wander, resets, tower interference."""
        hw = self._heading_wander(t)[0][:, 0]
        yr = self._yaw_resets(t)[0][:, 0]
        return self.heading_offset_rad + hw + yr + self._mag_rad(pos_ned_m)

    def errors_at(self, time_usec: np.ndarray | list[int], pos_ned_m: FloatArray | None = None) -> TelemetryError:
        """The errors at the given times (for plots and checks); ``pos_ned_m`` (N, 3) true positions for the
        tower's magnetic interference."""
        t = np.maximum(np.asarray(time_usec, dtype=np.float64).reshape(-1) / _USEC, 0.0)
        drift, _ = self._drift_at(t)
        yaw = self._att(t)[0][:, 2]
        gnss, _ = self._gnss_terms(t)
        out, _, inside = self._outage_terms(t)
        resets, _ = self._pos_resets(t)
        total = drift + gnss + resets + out + self.config.gps_noise_m * self._gps(t)
        heading = yaw + self._heading_terms(t, None if pos_ned_m is None else np.asarray(pos_ned_m, float))
        return TelemetryError(drift, yaw, total, gnss, heading, inside)

    def _drift_at(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        drift, rate, _ = self._drift(t)  # clamped to the grid: holds before 0 and after the horizon
        return drift, np.where(self._on_grid(t)[:, None], rate, 0.0)

    def status_at(self, time_usec: int) -> EkfStatus:
        """The reset counters and GNSS fix the autopilot reports at ``time_usec``."""
        t = max(float(time_usec) / _USEC, 0.0)
        n_xy = int(self._pos_resets.count(np.array([t]))[0]) + int(np.searchsorted(self._outage_end, t, "right"))
        n_yaw = int(self._yaw_resets.count(np.array([t]))[0])
        last_p: tuple[float, float, float] = (0.0, 0.0, 0.0)
        last_h = 0.0
        for te, d, h in self._resets:
            if te > t:
                break
            if h is not None:
                last_h = h
            if d is not None:
                last_p = (float(d[0]), float(d[1]), float(d[2]))
        _, _, inside = self._outage_terms(np.array([t]))
        return EkfStatus(int(time_usec), n_xy, n_yaw, (n_xy + n_yaw) % 256, last_p, last_h, not bool(inside[0]))

    def gnss_at(self, state: VehicleState) -> GnssSample:
        """The raw GNSS solution for the ground-truth ``state`` (GPS_RAW_INT): the GNSS error and the
        receiver's epoch-to-epoch noise (``raw_gnss_noise_m``, held between ``gps_rate_hz`` epochs), none of
        the EKF's own resets, dead reckoning or output jitter."""
        c = self.config
        t = np.array([max(state.time_usec / _USEC, 0.0)])
        drift, drift_rate = self._drift_at(t)
        g, gr = self._gnss_terms(t)
        noise = c.gps_noise_m * self._gps(t) + c.raw_gnss_noise_m * self._raw(t)
        pos = state.pos_ned_m + (drift + g + noise)[0]
        vel = state.vel_ned_m_s + (drift_rate + gr + c.vel_noise_m_s * self._vel(t))[0]
        fix_type = self.fix_type_at(state.time_usec)
        return GnssSample(state.time_usec, pos, vel, fix_type != 0, fix_type)

    def fix_type_at(self, time_usec: int) -> int:
        """The GPS_RAW_INT ``fix_type`` the receiver reports at ``time_usec``: its class's
        (:data:`RECEIVER_FIX_TYPE`: 3 for ``standard``, 6 RTK fixed for ``rtk``), 0 during an outage."""
        _, _, inside = self._outage_terms(np.array([max(time_usec / _USEC, 0.0)]))
        return 0 if bool(inside[0]) else RECEIVER_FIX_TYPE[self.config.receiver]

    def survey(self) -> TurbineSurveyError:
        """The turbine survey's error for this seed (added to the truth to give the surveyed turbine)."""
        c = self.config
        r = np.random.default_rng([self.seed, 21])
        d = r.standard_normal(4) * np.array([c.survey_h_m, c.survey_h_m, c.survey_v_m, c.survey_yaw_deg])
        return TurbineSurveyError((float(d[0]), float(d[1]), float(d[2])), float(d[3]))

    # ---- corruption ------------------------------------------------------------------------------
    def corrupt_samples(self, truth: TrajectorySamples) -> TrajectorySamples:
        """Telemetry for N ground-truth samples (vectorised :meth:`corrupt`)."""
        c = self.config
        t = np.maximum(truth.time_usec.astype(np.float64) / _USEC, 0.0)
        drift, drift_rate = self._drift_at(t)
        g, gr = self._gnss_terms(t)
        rs, rsr = self._pos_resets(t)
        out, outr, _ = self._outage_terms(t)
        pos = truth.pos_ned_m + drift + c.gps_noise_m * self._gps(t) + (g + rs + out)
        vel = truth.vel_ned_m_s + drift_rate + c.vel_noise_m_s * self._vel(t) + (gr + rsr + outr)
        rv = self._att(t)[0] + np.radians(c.attitude_noise_deg) * self._att_noise(t)
        rv[:, 2] += self._heading_terms(t, truth.pos_ned_m)
        q_wxyz = _quat_mul(_quat_from_rotvec(rv), truth.q_wxyz)  # world-frame error: R_err R_true
        q_wxyz /= np.linalg.norm(q_wxyz, axis=1, keepdims=True)
        q_wxyz *= np.where(q_wxyz[:, :1] < 0, -1.0, 1.0)
        gyro = truth.ang_vel_frd_rad_s + c.gyro_noise_rad_s * self._gyro(t)
        accel = truth.accel_frd_m_s2 + c.accel_noise_m_s2 * self._accel(t)
        return TrajectorySamples(
            truth.time_usec.copy(), pos, vel, q_wxyz, gyro, accel, truth.armed.copy(), truth.in_air.copy()
        )

    def corrupt(self, state: VehicleState) -> VehicleState:
        """Telemetry as the autopilot would report it for the ground-truth ``state`` (pure in time)."""
        s = TrajectorySamples(
            np.array([state.time_usec], dtype=np.int64),
            state.pos_ned_m[None, :],
            state.vel_ned_m_s[None, :],
            state.q_wxyz[None, :],
            state.ang_vel_frd_rad_s[None, :],
            state.accel_frd_m_s2[None, :],
            np.array([state.armed]),
            np.array([state.in_air]),
        )
        return self.corrupt_samples(s).state(0)
