"""The pose graph's settings and the types at its boundary: :class:`GraphConfig` (and the paper's
:data:`PAPER_GRAPH`), :class:`GraphSeed`, :class:`BodyWidths`, :class:`KeyframeResult`, :class:`RelativeMotionFrame`.

See :mod:`companion.core.graph` for the graph itself."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from companion.core.factors import DEFAULT_ROBUST_K, LineResidual, RobustLoss
from companion.core.frames import FloatArray, Pose
from companion.core.skeleton import TurbineAppearance
from companion.errors import ConfigError, ValidationError, require_finite


class RelativeMotionFrame(StrEnum):
    """How the relative-motion factor takes the GPS/IMU translation between two keyframes."""

    #: The GPS/IMU displacement in the world frame (GNSS positions), turned into the previous keyframe's
    #: estimated body frame: the heading error of the GPS/IMU attitude does not bend it (the default).
    WORLD = "world"
    #: ``T_gps[i-1]^-1 @ T_gps[i]``: the displacement in the GPS/IMU body frame (dead reckoning; the paper).
    BODY = "body"


@dataclass(frozen=True)
class GraphSeed:
    """Where a restarted graph begins: its first keyframe's prior is the correction applied to its GPS/IMU
    pose (:func:`companion.core.correction_filter.apply_correction`).

    ``correction`` (:func:`~companion.core.correction_filter.correction_from_poses`: rotation at the vehicle,
    position offset in world NED) as last trusted before the restart, with the 1-sigma
    uncertainty (metres, radians; isotropic) it has grown to since. GPS/IMU errors change slowly, so after a
    loss of seconds this is a far better start than the bare GPS/IMU pose (metres off late in a flight).
    """

    correction: Pose
    sigma_translation_m: float
    sigma_rotation_rad: float

    def __post_init__(self) -> None:
        if not isinstance(self.correction, Pose):
            raise ValidationError(f"graph seed correction must be a Pose, got {type(self.correction).__name__}")
        require_finite("graph seed sigmas", [self.sigma_translation_m, self.sigma_rotation_rad])
        if self.sigma_translation_m <= 0.0 or self.sigma_rotation_rad <= 0.0:
            raise ValidationError(
                f"graph seed sigmas must be positive, got {self.sigma_translation_m} m / {self.sigma_rotation_rad} rad"
            )


@dataclass(frozen=True)
class GraphConfig:
    """Pose-graph settings (the paper's symbols in comments). Sigmas are standard deviations."""

    #: The GPS/IMU relative motion between keyframes: position smoothed with the velocity (metres), attitude
    #: integrated from the gyros (~0.1 deg per step: heading drifts by degrees per minute, not per step). Taken
    #: as a world-frame displacement it carries no heading error, only the GNSS drift since the last keyframe
    #: and what the smoother leaves of the GPS noise: a few centimetres. 0.03 m, measured on nine SITL flights
    #: (v4, against 0.1 m, the value for body-frame steps, which the heading error bent): position -11 %,
    #: attitude -9 %; 0.015 m and 0.05 m gave -7 % and -6 %. With 0.1 m a network's offset that persists for a
    #: few seconds (a weakly seen stretch of the inspection) dragged the chain along with it.
    odom_sigma_translation_m: float = 0.03  # beta^t, per keyframe step
    odom_sigma_rotation_rad: float = 0.002  # beta^q, per keyframe step
    #: A Cauchy loss (sigmas of the whitened residual; None: Gaussian) on the factors that carry the GPS/IMU
    #: displacement between keyframes: the relative motion, as two factors (translation and rotation, 3-D
    #: each, so a position step leaves the gyro's rotation its weight), and the Gauss-Markov transition
    #: (``telemetry_gauss_markov``). A GNSS step (multipath or satellites near the tower: 0.5-3 m within an
    #: epoch, no counter) or an EKF position/yaw reset (lane switch, after an outage: 1-2 m, 2-4 deg) is tens
    #: of sigmas of one step (3 cm, 0.002 rad; ~0.2 m for the transition of a 2.5 m receiver 0.25 s apart); with
    #: Gaussian factors the chain carries it as motion and the images that contradict it can only pull the
    #: whole history: the estimate settles in between, metres and a degree off with a confident covariance
    #: (``harsh``). With the loss a step the images keep contradicting breaks the chain there; within a few
    #: sigmas it is the Gaussian factor. 2, with ``telemetry_gauss_markov`` and ``relock_from_images``: the
    #: 2 m reset the gate accepts in tests/app/test_pipeline_lock.py is within 0.4 m 3 s after it (Gaussian:
    #: 2.2-2.5 m for 3 s; a Gaussian Gauss-Markov factor: 1.0-1.1 m; one loss on the 6-D residual: 1.7 deg of
    #: yaw at the step). The three together on the whole matrix (results/matrix/README.md, 2026-12-20 06:30,
    #: geometric means): harsh 3.75 -> 2.97 m, position NEES 19.4 -> 11.7, beyond 3 sigma down on all four
    #: flights (onshore_default 1115 -> 279, hard_drift 660 -> 339); realistic 0.949 -> 0.920 m; benign 0.532
    #: -> 0.521 m. Worse: realistic onshore_default 0.885 -> 0.917 m, benign offshore_large 0.515 -> 0.535 m,
    #: and harsh offshore_large (11 m telemetry error, 10 m off either way: NEES 111 -> 146).
    odom_cauchy_k: float | None = 2.0
    #: How fast the rate of the GPS/IMU position error may change (m/s per sqrt(s); None: no drift-rate factor,
    #: the paper's graph). GNSS/INS position errors drift smoothly over tens of seconds, so the correction's rate
    #: seen over the last keyframes carries on (:func:`companion.core.factors.drift_rate_factor`): where the
    #: images fix a direction weakly, the chain follows the drift's trend instead of holding a constant offset.
    #: The factor assumes an integrated random walk (a drifting velocity bias). Off by default: on the errors
    #: of a real GNSS/INS (an offset present from take-off that wanders as a Gauss-Markov process, with steps;
    #: ``sitl`` profiles ``realistic``, ``harsh``) it extrapolates a rate that is not there: 0.003 against
    #: none, three scenarios x 40 s offline, position 0.76 vs 0.54 m (realistic, worse on all three), 2.10 vs
    #: 1.59 m (harsh, default scenario), attitude 0.59 vs 0.62 deg. On the model it assumes (``benign``) 0.003 was
    #: -10 % position on nine flights (README): set it there, or from your vehicle's logs if its correction
    #: drifts at a steady rate.
    drift_rate_sigma_m_per_s_sqrt_s: float | None = None
    #: The frame of the relative motion's translation (see the module docstring).
    relative_motion_frame: RelativeMotionFrame = RelativeMotionFrame.WORLD
    #: The first keyframe's prior around its GPS/IMU pose (1 sigma per axis; None: the receiver's
    #: ``telemetry_sigma_translation_m``, 1 m where that is unset too; with ``telemetry_gauss_markov`` the
    #: process's own ``N(0, sigma^2)`` on the first keyframe is then that prior, not counted twice). 1 m,
    #: tighter than a standard receiver's 2.5 m: with 3 m (2026-12-19) or the receiver's 2.5 m (None, with the
    #: three switches ``odom_cauchy_k``, ``telemetry_gauss_markov``, ``relock_from_images``, 2026-12-20) a
    #: tower-only view leaves an axis wider than health's ``max_position_cov_trace_m2`` (4 m^2), so nothing is
    #: sent until the rotor is seen: 81-83 % of the flight sent instead of 99 % (first estimate at ~23 s
    #: instead of 1 s on hard_drift), and no better where it was sent against the same switches with 1 m:
    #: hard_drift benign 0.678 vs 0.653 m, harsh 1.78-1.96 vs 1.66 m; offshore_large benign 0.580 vs 0.535 m
    #: (its first lock sent 2.3 m off); realistic hard_drift 0.540 vs 0.563 m (results/matrix/README.md).
    #: With 1 m a first lock from 4 m / 3 deg passes (tests/app/test_pipeline_lock.py: the gate's chi2 of a
    #: 4 m correction against 1 m is 16, under ``innovation_gate_chi2``), but ``harsh`` first locks start
    #: 3.6 m off with a 1 m sigma.
    prior_sigma_translation_m: float | None = 1.0
    prior_sigma_rotation_rad: float = 0.05
    #: Pixel precision of the shipped CNN's peaks (heatmap pixels; points median ~3.4 px, lines ~1 px).
    point_sigma_px: float = 4.0  # beta^p
    line_sigma_px: float = 1.5  # beta^q of the line correspondences
    #: Sigma (px) of a tower or blade sample where another body's projection passes near
    #: (``Correspondences.line_ambiguous``): the network's response there may be the other body's, and the edge
    #: refinement leaves it alone. Measured at the true pose with v4 on two SITL flights: RMS 2.0-3.3 px
    #: against 0.8-1.7 px for the other unrefined samples and 0.3-0.9 px for refined ones. 3 px on nine flights
    #: (against line_sigma_px for all): attitude -10 %, position unchanged (+0.5 %) (None: line_sigma_px).
    ambiguous_line_sigma_px: float | None = 3.0
    #: Roll/pitch prior on every keyframe from its GPS/IMU attitude (rad; None: none, the paper's graph).
    tilt_sigma_rad: float | None = 0.01
    #: A weak prior on every keyframe from its own GPS/IMU pose (metres, rad; None: none, the paper's graph,
    #: where only the first keyframe has one). Where the images fix a direction weakly (the tower alone in
    #: view: its column trades heading against sideways position), a small consistent bias of the network
    #: would otherwise move the whole chain along that direction, anchored only by the first prior.
    telemetry_sigma_translation_m: float | None = None
    telemetry_sigma_rotation_rad: float | None = None
    #: How long the GPS/IMU error stays correlated (seconds; None: white, each keyframe's prior independent). A
    #: GNSS/INS error is an offset that wanders with a time constant of tens of seconds to minutes (the
    #: correction filter's ``wander_tau_s``): a keyframe ``dt`` after the previous one brings only ``dt / tau`` of
    #: an independent fix, so its prior's sigmas are scaled by ``sqrt(tau / dt)``. Otherwise a hundred keyframes
    #: pin the pose to the telemetry ten times tighter than its error, and the weakly seen directions (the tower
    #: alone: along it and around it) keep the GPS/IMU offset with a covariance that denies it.
    telemetry_correlation_s: float | None = 60.0
    #: Take the GPS/IMU *position* error as the first-order Gauss-Markov process it is (stationary sigma
    #: ``telemetry_sigma_translation_m``, time constant ``telemetry_correlation_s``;
    #: :func:`companion.core.factors.telemetry_gauss_markov_factor`): a factor between consecutive keyframes
    #: and ``N(0, sigma^2)`` on the first, instead of each keyframe's prior inflated by ``sqrt(tau / dt)``. The
    #: inflated priors hold the chain's *mean* offset but leave it free to wander between keyframes by the
    #: relative motion's 3 cm a step, whatever the receiver: on ``rtk`` (0.05 m) the estimate wandered with the
    #: network's view-dependent errors, 0.09-0.35 m against the telemetry's 0.02-0.13 m (results/matrix). The
    #: process bounds that wander by the receiver's own accuracy, and for a standard receiver (2.5 m: 0.2 m a
    #: step) changes little. The rotation keeps the inflated prior. A GNSS/INS error is such a process: the
    #: receiver's error wanders with a time constant of tens of seconds to minutes (single-frequency GNSS,
    #: ``[filter] wander_tau_s``), and the EKF follows it. With ``odom_cauchy_k`` its transition gives way to
    #: a step (the matrix with it: see ``odom_cauchy_k``). False: the inflated priors.
    telemetry_gauss_markov: bool = True
    #: How well the images fix the position at best (m, 1 sigma per axis; None: no floor): the shipped CNN's
    #: errors change with the view and do not average away over keyframes (``rtk`` flights, where the
    #: telemetry is 2-13 cm: the estimate's position error was 8-35 cm, 8-17 cm with the Gauss-Markov chain,
    #: results/matrix). Where the receiver's ``telemetry_sigma_translation_m`` is below it (RTK), a keyframe's
    #: position is the telemetry's, with that sigma, and the graph's position is its check: when the two
    #: disagree beyond chi2 11.34 (3 DoF, 99 %) against both sigmas, the graph's estimate is sent with the
    #: disagreement added to its covariance (the RTK solution may have dropped to float). Only while the
    #: receiver reports RTK fixed (GPS_RAW_INT ``fix_type`` 6, ``add_keyframe``'s ``gnss_fix_type``): float
    #: (0.2-1 m), DGPS or a 3D fix (1-3 m), or no fix type known, send the graph's estimate. The attitude is
    #: always the graph's (the compass heading is no better with RTK).
    image_position_floor_m: float | None = 0.15
    #: White jitter (m, per axis) of the autopilot's position output between keyframes, on top of the
    #: Gauss-Markov process: the EKF output predictor integrates the IMU between GNSS fusions, so its
    #: high-frequency noise is millimetres (PX4 EKF2's output complementary filter; ``sitl``'s profiles put
    #: 5 mm (rtk) to 2 cm on it).
    telemetry_jitter_m: float = 0.005
    #: A line with n matched samples counts as at most this many independent ones: each sample's sigma is
    #: scaled by sqrt(n / line_effective_samples) when n is larger (None: every sample independent, the paper).
    line_effective_samples: float | None = 4.0
    #: How far (1 sigma) the visible middle of each body may lie off its skeleton line or point, as a fraction
    #: of the body's size (0: an ideal thin skeleton, as the paper and the oracle heatmaps assume). A round
    #: tower's silhouette is centred on its axis; a blade's (flat, elliptic) and the nacelle's are not, seen
    #: obliquely; the hub centre and the tower top are inside bodies. For a 2 MW turbine: 0.1 m (tower),
    #: 0.8 m (nacelle), 0.1 m (blade), 0.5 m (points). The blade's was 0.125 chords (0.4 m), set with v1 before
    #: the edge refinement put blade samples on the silhouette's middle; with v4 and edges on, 0.03 chords,
    #: measured on nine SITL flights: position -12 %, attitude -2 % (0.06: -9 %, -3 %).
    tower_axis_sigma_diameters: float = 0.03  # of the tower's mean diameter
    nacelle_axis_sigma_heights: float = 0.22  # of the nacelle's height
    blade_axis_sigma_chords: float = 0.03  # of the blade's root chord
    point_body_sigma_hub_diameters: float = 0.16  # of the hub's diameter
    #: How well the turbine description's nacelle yaw is known (deg, 1 sigma; None: exactly). It turns with the
    #: wind, and the yaw a SCADA log or a survey gives is good to a few degrees: the rotor's samples, r metres
    #: from the tower's axis, are then r * sigma off (a blade tip at 45 m: 2.4 m for 3 deg), while the round
    #: tower is not. Needs the tower's position (``BodyWidths.tower_axis_ne_m``; the pipeline gives it).
    nacelle_yaw_sigma_deg: float | None = 3.0
    #: Estimate the nacelle yaw (:mod:`companion.core.graph.nacelle`): one state shared by every keyframe, with
    #: ``nacelle_yaw_sigma_deg`` as its prior, instead of each rotor sample weighted by ``r * sigma``. That error
    #: is the same in every keyframe, so the per-sample weighting let the keyframes average it away: on the
    #: ``realistic`` profile (a 2 deg survey) the estimate's yaw followed the surveyed rotor (2.5-3.0 deg off on
    #: the three flights whose survey was 2.8-3.0 deg off) with a yaw NEES of 9-15. Needs the tower's position
    #: (``BodyWidths.tower_axis_ne_m``); a fixed-lag smoother keeps it in its window (re-stamped at every
    #: update, never marginalised: ``backends._FixedLagBackend``).
    nacelle_yaw_state: bool = True
    robust_loss: RobustLoss = RobustLoss.HUBER
    #: Robust threshold in sigmas (None: the usual 95 % efficiency constant of the loss).
    robust_k: float | None = None
    #: Point-to-line by default: a line match observes only the offset across the line (see the paper eval).
    line_residual: LineResidual = LineResidual.POINT_TO_LINE
    #: Re-associations at the keyframe's own fit (image + prediction, see ``local_fit``) before it enters the
    #: graph (cheap: no solver update), then re-associations at the graph's estimate, each replacing the image
    #: factor through ``removeFactorIndices``.
    local_association_iterations: int = 1
    reassociation_iterations: int = 1
    #: When the first association of a keyframe (at the GPS/IMU prediction) is to be fitted, fit first only the
    #: landmarks of which the turbine has one (tower base, top, hub; tower and nacelle lines), then associate
    #: everything at that fit. The three blades share a class and are associated by proximity: a prediction
    #: tens of degrees off can lay one blade's projection on another's (the paper eval's 10 deg/node cells).
    #: Off: one association of all classes at the prediction (the live app's predictions are within ~1 deg).
    single_instance_first: bool = False
    #: Sigma floor (px) of the first association of each keyframe, made at the GPS/IMU prediction: found that
    #: far from the truth, a correspondence may belong to a neighbouring line or tip. The fit it gives only
    #: seeds the re-associations, which use the sigmas above (None: no floor; set it when those sigmas are far
    #: below a pixel, as for the paper eval's error-free heatmaps).
    prediction_sigma_px: float | None = None
    min_correspondences: int = 3
    #: Drop a line whose matched samples run within this angle of the search direction.
    min_line_search_angle_deg: float = 30.0
    #: After its update, a keyframe whose correspondences still miss its estimate by more than this RMS
    #: (heatmap pixels: points by distance, lines along their normal) loses its image factor and follows the
    #: GPS/IMU chain (None: no check). Catches network outputs no pose near the prediction explains, which
    #: would otherwise drag the graph (a CNN fits to ~2 px where it sees the turbine right).
    max_fit_rms_px: float | None = 4.0
    #: Refuse a keyframe's correspondences whose correction of the prediction has a larger chi2 (6 DoF)
    #: against the predicted covariance (None: no gate).
    innovation_gate_chi2: float | None = 50.0
    #: Re-lock: when this many consecutive keyframes had their images refused (innovation gate or fit check)
    #: and the corrections the gate's fits asked for agree with each other (within ``relock_consistency_m`` plus
    #: a fifth of their size, and 1 deg; outliers disagree), the chain is what is wrong (a GNSS step or an EKF
    #: reset carried into it: 0.5-3 m), not the images: the pipeline restarts the graph from the GPS/IMU pose
    #: with the first keyframe's prior (``prior_sigma_*``), and the images place it again (None: never). 4
    #: keyframes: about 1 s at the default rate, well within the carried correction's trust (``[health]``).
    relock_after_refusals: int | None = 4
    relock_consistency_m: float = 0.3
    #: Where a re-lock restarts the graph: True, at the correction the newest refused image asked for (its
    #: local fit against the GPS/IMU pose; the refused fits agree, or there is no re-lock), with the first
    #: keyframe's prior sigmas; False, at the bare GPS/IMU pose. From the bare pose a new graph has the whole
    #: GNSS origin offset and the survey error to find again through a 1 m prior (``harsh``: 3.4 m off after a
    #: 2 m EKF reset, and it locked 2-3 m off); the fit keeps what the old graph had found and moves by the step.
    #: An EKF reset or a GNSS step moves the GPS/IMU pose, not the turbine: the images' correction after it is
    #: the old one plus the step, which the refused fits measured (the matrix with it: see ``odom_cauchy_k``).
    relock_from_images: bool = True
    #: ... and, whatever the covariance says, a correction larger than these (a sanity limit).
    max_correction_m: float = 20.0
    max_correction_rad: float = 0.6
    #: Degenerate above this condition number of the image information (see ``image_condition``).
    max_image_condition: float = 1e5
    #: Points nearer than this in front of the camera are ignored at a linearisation point.
    min_depth_m: float = 0.2
    #: iSAM2 relinearises a keyframe whose update exceeds these (rotation rad, translation m).
    relinearize_threshold_rad: float = 1e-2
    relinearize_threshold_m: float = 5e-2
    relinearize_skip: int = 1
    #: Only the newest N keyframes are relinearised by iSAM2 (older ones keep their linearisation point; None:
    #: all). Bounds the cost of an update on long flights.
    relinearize_window_keyframes: int | None = 20
    #: Fixed-lag smoothing window, in keyframes or seconds (at most one; neither = full iSAM2).
    fixed_lag_keyframes: int | None = None
    fixed_lag_s: float | None = None
    #: Batch Gauss-Newton stopping rule.
    batch_max_iterations: int = 50
    batch_relative_error_tol: float = 1e-10

    def __post_init__(self) -> None:
        fields = {
            "odom_sigma_translation_m": self.odom_sigma_translation_m,
            "odom_sigma_rotation_rad": self.odom_sigma_rotation_rad,
            "prior_sigma_rotation_rad": self.prior_sigma_rotation_rad,
            "point_sigma_px": self.point_sigma_px,
            "line_sigma_px": self.line_sigma_px,
            "max_image_condition": self.max_image_condition,
            "max_correction_m": self.max_correction_m,
            "max_correction_rad": self.max_correction_rad,
        }
        for name, v in fields.items():
            if not (np.isfinite(v) and v > 0.0):
                raise ConfigError(f"graph config {name} must be positive and finite, got {v}")
        if self.innovation_gate_chi2 is not None and not self.innovation_gate_chi2 > 0.0:
            raise ConfigError(f"graph config innovation_gate_chi2 must be positive, got {self.innovation_gate_chi2}")
        for name, v in (
            ("tower_axis_sigma_diameters", self.tower_axis_sigma_diameters),
            ("nacelle_axis_sigma_heights", self.nacelle_axis_sigma_heights),
            ("blade_axis_sigma_chords", self.blade_axis_sigma_chords),
            ("point_body_sigma_hub_diameters", self.point_body_sigma_hub_diameters),
        ):
            if not (np.isfinite(v) and v >= 0.0):
                raise ConfigError(f"graph config {name} must be >= 0 and finite, got {v}")
        for name, opt in (
            ("prior_sigma_translation_m", self.prior_sigma_translation_m),
            ("tilt_sigma_rad", self.tilt_sigma_rad),
            ("drift_rate_sigma_m_per_s_sqrt_s", self.drift_rate_sigma_m_per_s_sqrt_s),
            ("telemetry_sigma_translation_m", self.telemetry_sigma_translation_m),
            ("telemetry_sigma_rotation_rad", self.telemetry_sigma_rotation_rad),
            ("telemetry_correlation_s", self.telemetry_correlation_s),
            ("nacelle_yaw_sigma_deg", self.nacelle_yaw_sigma_deg),
            ("line_effective_samples", self.line_effective_samples),
            ("odom_cauchy_k", self.odom_cauchy_k),
            ("image_position_floor_m", self.image_position_floor_m),
            ("ambiguous_line_sigma_px", self.ambiguous_line_sigma_px),
            ("max_fit_rms_px", self.max_fit_rms_px),
            ("prediction_sigma_px", self.prediction_sigma_px),
        ):
            if opt is not None and not (np.isfinite(opt) and opt > 0.0):
                raise ConfigError(f"graph config {name} must be positive and finite, got {opt}")
        if not (np.isfinite(self.telemetry_jitter_m) and self.telemetry_jitter_m >= 0.0):
            raise ConfigError(f"graph config telemetry_jitter_m must be >= 0 and finite, got {self.telemetry_jitter_m}")
        if self.robust_k is not None and not (np.isfinite(self.robust_k) and self.robust_k > 0.0):
            raise ConfigError(f"graph config robust_k must be positive, got {self.robust_k}")
        if not 0 <= self.reassociation_iterations <= 20:
            raise ConfigError(
                f"graph config reassociation_iterations must be within [0, 20], got {self.reassociation_iterations}"
            )
        if not 0 <= self.local_association_iterations <= 20:
            raise ConfigError(
                "graph config local_association_iterations must be within [0, 20], "
                f"got {self.local_association_iterations}"
            )
        if self.min_correspondences < 1:
            raise ConfigError(f"graph config min_correspondences must be >= 1, got {self.min_correspondences}")
        if self.relock_after_refusals is not None and self.relock_after_refusals < 2:
            raise ConfigError(f"graph config relock_after_refusals must be >= 2, got {self.relock_after_refusals}")
        if not (np.isfinite(self.relock_consistency_m) and self.relock_consistency_m > 0.0):
            raise ConfigError(f"graph config relock_consistency_m must be positive, got {self.relock_consistency_m}")
        if not 0.0 <= self.min_line_search_angle_deg < 90.0:
            raise ConfigError(
                f"graph config min_line_search_angle_deg must be within [0, 90), got {self.min_line_search_angle_deg}"
            )
        for name, v in (
            ("relinearize_threshold_rad", self.relinearize_threshold_rad),
            ("relinearize_threshold_m", self.relinearize_threshold_m),
        ):
            if not (np.isfinite(v) and v >= 0.0):
                raise ConfigError(f"graph config {name} must be >= 0, got {v}")
        if self.relinearize_window_keyframes is not None and self.relinearize_window_keyframes < 2:
            raise ConfigError(
                f"graph config relinearize_window_keyframes must be >= 2, got {self.relinearize_window_keyframes}"
            )
        if self.relinearize_skip < 1:
            raise ConfigError(f"graph config relinearize_skip must be >= 1, got {self.relinearize_skip}")
        if self.fixed_lag_keyframes is not None and self.fixed_lag_s is not None:
            raise ConfigError("graph config: set fixed_lag_keyframes or fixed_lag_s, not both")
        if self.fixed_lag_keyframes is not None and self.fixed_lag_keyframes < 2:
            raise ConfigError(f"graph config fixed_lag_keyframes must be >= 2, got {self.fixed_lag_keyframes}")
        if self.fixed_lag_s is not None and not (np.isfinite(self.fixed_lag_s) and self.fixed_lag_s > 0.0):
            raise ConfigError(f"graph config fixed_lag_s must be positive, got {self.fixed_lag_s}")
        if self.min_depth_m <= 0.0:
            raise ConfigError(f"graph config min_depth_m must be positive, got {self.min_depth_m}")
        if self.batch_max_iterations < 1:
            raise ConfigError("graph config batch_max_iterations must be >= 1")

    @property
    def first_prior_sigma_translation_m(self) -> float:
        """The first keyframe's position sigma (m): ``prior_sigma_translation_m``, else the receiver's."""
        if self.prior_sigma_translation_m is not None:
            return float(self.prior_sigma_translation_m)
        if self.telemetry_sigma_translation_m is not None:
            return float(self.telemetry_sigma_translation_m)
        return 1.0

    @property
    def robust_threshold(self) -> float:
        return DEFAULT_ROBUST_K[self.robust_loss] if self.robust_k is None else float(self.robust_k)

    @property
    def fixed_lag(self) -> bool:
        return self.fixed_lag_keyframes is not None or self.fixed_lag_s is not None


#: The paper's graph (III-C) with ideal measurements: no tilt factor, every line sample an independent 1-px
#: measurement of a thin skeleton, loose rotation factors. Its simulated evaluation corrupts all three rotation
#: axes alike (so there the autopilot's tilt is no better than its heading) and renders exact heatmaps.
PAPER_GRAPH = GraphConfig(
    prior_sigma_translation_m=1.0,
    nacelle_yaw_sigma_deg=None,
    odom_sigma_translation_m=0.1,
    odom_sigma_rotation_rad=0.035,
    drift_rate_sigma_m_per_s_sqrt_s=None,
    prior_sigma_rotation_rad=0.1,
    point_sigma_px=1.0,
    line_sigma_px=1.0,
    tilt_sigma_rad=None,
    line_effective_samples=None,
    ambiguous_line_sigma_px=None,
    tower_axis_sigma_diameters=0.0,
    nacelle_axis_sigma_heights=0.0,
    blade_axis_sigma_chords=0.0,
    point_body_sigma_hub_diameters=0.0,
    max_fit_rms_px=None,
    relative_motion_frame=RelativeMotionFrame.BODY,
    odom_cauchy_k=None,
    telemetry_gauss_markov=False,
    relock_from_images=False,
)


@dataclass(frozen=True)
class BodyWidths:
    """Sizes (m) of the turbine's bodies that scale the off-axis sigmas (:class:`GraphConfig`): the tower's
    mean diameter, the nacelle's height, a blade's root chord, the hub's diameter."""

    tower_m: float
    nacelle_m: float
    blade_m: float
    hub_m: float
    #: Where the tower's axis stands (north, east; m, world NED), for the nacelle yaw's uncertainty
    #: (``GraphConfig.nacelle_yaw_sigma_deg``; None: not known, not added).
    tower_axis_ne_m: tuple[float, float] | None = None

    @classmethod
    def of(cls, appearance: TurbineAppearance, tower_axis_ne_m: tuple[float, float] | None = None) -> BodyWidths:
        a = appearance
        return cls(
            0.5 * (a.tower_base_diameter_m + a.tower_top_diameter_m),
            a.nacelle_height_m,
            a.blade_root_chord_m,
            a.hub_diameter_m,
            tower_axis_ne_m,
        )


@dataclass(frozen=True)
class KeyframeResult:
    """The estimate of one keyframe right after it was added (what goes to the autopilot).

    ``covariance_6x6``: x, y, z (m, NED), roll, pitch, yaw (rad) — VISION_POSITION_ESTIMATE order.
    ``n_points`` / ``n_lines``: correspondences in the final image factor (0 when none was added);
    ``image_condition``: see :meth:`KeyframeEstimator.image_condition` (inf without an image factor);
    ``image_rejected``: the correspondences were refused by the innovation gate (chi2 ``innovation_chi2`` of
    the correction they asked for, against the predicted covariance) or by the post-fit check
    (``max_fit_rms_px``); ``solver_failure``: the solver threw on this keyframe's image factor (e.g. an
    indeterminate system), which was dropped and the graph re-solved. ``solve_time_s``: time spent in the graph
    (factor building, updates, covariance), ``measure()`` excluded; ``measure_time_s``: time spent in
    ``measure()``. ``T_world_body_refused``: when ``image_rejected`` by the innovation gate, the pose this
    keyframe's image alone asked for (its local fit; for diagnostics and scoring: how long good corrections
    were refused), else None. ``nacelle_yaw_*``: see below.
    """

    index: int
    time_usec: int
    T_world_body: Pose
    T_world_body_predicted: Pose
    covariance_6x6: FloatArray
    n_points: int
    n_lines: int
    degenerate: bool
    image_rejected: bool
    solver_failure: bool
    innovation_chi2: float
    image_condition: float
    solve_time_s: float
    measure_time_s: float
    associations: int
    T_world_body_refused: Pose | None = None
    #: The nacelle yaw state after this keyframe (rad: the turn of the rotor from the turbine description's,
    #: and its 1 sigma; ``GraphConfig.nacelle_yaw_state``), None without that state.
    nacelle_yaw_rad: float | None = None
    nacelle_yaw_sigma_rad: float | None = None
