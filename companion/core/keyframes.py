"""When to take a keyframe: time, distance and rotation since the last one, turbine in view, usable image.

A keyframe is a node of the pose graph (paper III-B): GPS/IMU pose + CNN heatmaps + correspondences.
:class:`KeyframeSelector` decides per camera frame; it is pure (no clock, no I/O): the caller passes the
frame's time, the telemetry body pose, the fraction of the turbine prior in view
(:meth:`companion.core.heatmaps.ProjectedSkeleton.visible_fraction`) and :func:`image_quality`.

Order of the checks: unusable image or turbine not in view -> skip; the first usable frame -> take;
closer than ``min_interval_s`` to the last keyframe -> skip; then take when ``max_interval_s`` has passed,
or the body moved ``min_distance_m`` or turned ``min_rotation_deg`` since the last keyframe.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from enum import Enum

import cv2
import numpy as np

from companion.core.frames import Pose
from companion.errors import ValidationError, require_finite

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class KeyframePolicy:
    """Keyframe thresholds. Image thresholds refer to 8-bit grey levels (0..255) at the CNN input size.

    ``min_sharpness`` depends on resolution, scene and sensor noise: the variance of the Laplacian of a sharp
    320x240 view of a turbine against sky is typically tens to hundreds, a defocused one a few; sensor noise
    raises it (20x the noise variance), so noisy blurred frames can pass.
    """

    min_interval_s: float = 0.2
    max_interval_s: float = 1.0
    min_distance_m: float = 1.0
    min_rotation_deg: float = 5.0
    #: Fraction of skeleton lines of the prior that must be visible (0..1).
    min_prior_visible_fraction: float = 0.2
    #: Mean grey level below which the image is black (lens cap, night, dead sensor).
    black_mean_max: float = 10.0
    #: Grey level counting as saturated, and the fraction of such pixels above which the image is unusable.
    saturated_level: float = 250.0
    saturated_fraction_max: float = 0.6
    #: Variance of the Laplacian below which the image is blurred.
    min_sharpness: float = 2.0
    #: Standard deviation of the grey levels below which the image shows nothing (fog, lens cap, glare);
    #: sensor noise alone passes the sharpness test, so this catches featureless frames.
    min_contrast: float = 4.0

    def __post_init__(self) -> None:
        vals = [
            self.min_interval_s,
            self.max_interval_s,
            self.min_distance_m,
            self.min_rotation_deg,
            self.min_prior_visible_fraction,
            self.black_mean_max,
            self.saturated_level,
            self.saturated_fraction_max,
            self.min_sharpness,
            self.min_contrast,
        ]
        require_finite("keyframe policy", vals)
        if min(vals) < 0.0:
            raise ValidationError("keyframe policy values must all be >= 0")
        if self.max_interval_s < self.min_interval_s:
            raise ValidationError(
                f"keyframe max_interval_s ({self.max_interval_s}) must be >= min_interval_s ({self.min_interval_s})"
            )
        if self.min_prior_visible_fraction > 1.0 or self.saturated_fraction_max > 1.0:
            raise ValidationError("keyframe fractions must be within [0, 1]")


@dataclass(frozen=True)
class ImageQuality:
    """Grey-level statistics of one frame: mean and standard deviation (0..255), saturated fraction (0..1),
    variance of the Laplacian."""

    mean: float
    saturated_fraction: float
    sharpness: float
    contrast: float = float("inf")


class KeyframeReason(Enum):
    """Why a frame was taken (``FIRST``, ``INTERVAL``, ``DISTANCE``, ``ROTATION``) or skipped (the rest)."""

    FIRST = "first"
    INTERVAL = "interval"
    DISTANCE = "distance"
    ROTATION = "rotation"
    TOO_SOON = "too_soon"
    NOT_DUE = "not_due"
    NOT_IN_VIEW = "not_in_view"
    IMAGE_BLACK = "image_black"
    IMAGE_SATURATED = "image_saturated"
    IMAGE_BLURRED = "image_blurred"
    IMAGE_FEATURELESS = "image_featureless"


@dataclass(frozen=True)
class KeyframeDecision:
    take: bool
    reason: KeyframeReason


def image_quality(gray: np.ndarray, saturated_level: float = 250.0) -> ImageQuality:
    """Statistics of a grey (H, W) or BGR (H, W, 3) image, uint8 or float in 0..255.

    Sharpness is the variance of the 3x3 Laplacian (OpenCV ``Laplacian``, ksize=1).
    """
    img = np.asarray(gray)
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img.astype(np.float32), cv2.COLOR_BGR2GRAY)
    if img.ndim != 2 or img.size == 0:
        raise ValidationError(f"image must be (H, W) grey or (H, W, 3) BGR, got shape {np.shape(gray)}")
    f = img.astype(np.float32, copy=False)
    if not np.isfinite(f).all():
        raise ValidationError("image contains NaN/inf pixels")
    lap = cv2.Laplacian(f, cv2.CV_32F, ksize=1)
    return ImageQuality(
        mean=float(f.mean()),
        saturated_fraction=float(np.count_nonzero(f >= saturated_level)) / f.size,
        sharpness=float(lap.var()),
        contrast=float(f.std()),
    )


def image_problem(q: ImageQuality, policy: KeyframePolicy) -> KeyframeReason | None:
    """The reason the image is unusable, or None when it is fine."""
    if q.mean < policy.black_mean_max:
        return KeyframeReason.IMAGE_BLACK
    if q.saturated_fraction > policy.saturated_fraction_max:
        return KeyframeReason.IMAGE_SATURATED
    if q.sharpness < policy.min_sharpness:
        return KeyframeReason.IMAGE_BLURRED
    if q.contrast < policy.min_contrast:
        return KeyframeReason.IMAGE_FEATURELESS
    return None


class KeyframeSelector:
    """Stateful keyframe decision: remembers the time and body pose of the last keyframe taken."""

    def __init__(self, policy: KeyframePolicy | None = None) -> None:
        self.policy = policy or KeyframePolicy()
        self._last_time_usec: int | None = None
        self._last_pose: Pose | None = None

    @property
    def last_time_usec(self) -> int | None:
        return self._last_time_usec

    def reset(self) -> None:
        """Forget the last keyframe (the next usable frame is taken as ``FIRST``)."""
        self._last_time_usec = None
        self._last_pose = None

    def decide(
        self, time_usec: int, T_world_body: Pose, prior_visible_fraction: float, image_quality: ImageQuality
    ) -> KeyframeDecision:
        """Take or skip this frame; a taken frame becomes the new reference.

        Raises:
            ValidationError: time earlier than the last keyframe's, or a non-finite visible fraction.
        """
        require_finite("prior_visible_fraction", prior_visible_fraction)
        if self._last_time_usec is not None and time_usec < self._last_time_usec:
            raise ValidationError(
                f"keyframe time_usec went backwards: {time_usec} < last keyframe {self._last_time_usec}"
            )
        p = self.policy
        problem = image_problem(image_quality, p)
        if problem is not None:
            return KeyframeDecision(False, problem)
        if prior_visible_fraction < p.min_prior_visible_fraction or prior_visible_fraction <= 0.0:
            return KeyframeDecision(False, KeyframeReason.NOT_IN_VIEW)
        if self._last_time_usec is None or self._last_pose is None:
            return self._take(time_usec, T_world_body, KeyframeReason.FIRST)
        dt_s = (time_usec - self._last_time_usec) * 1e-6
        if dt_s < p.min_interval_s:
            return KeyframeDecision(False, KeyframeReason.TOO_SOON)
        if dt_s >= p.max_interval_s:
            return self._take(time_usec, T_world_body, KeyframeReason.INTERVAL)
        dist_m, rot_rad = self._last_pose.distance_to(T_world_body)
        if dist_m >= p.min_distance_m:
            return self._take(time_usec, T_world_body, KeyframeReason.DISTANCE)
        if np.degrees(rot_rad) >= p.min_rotation_deg:
            return self._take(time_usec, T_world_body, KeyframeReason.ROTATION)
        return KeyframeDecision(False, KeyframeReason.NOT_DUE)

    def _take(self, time_usec: int, T_world_body: Pose, reason: KeyframeReason) -> KeyframeDecision:
        self._last_time_usec = int(time_usec)
        self._last_pose = T_world_body
        log.debug("keyframe at %d us (%s)", time_usec, reason.value)
        return KeyframeDecision(True, reason)
