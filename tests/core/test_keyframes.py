"""Keyframe policy: time / distance / rotation triggers, prior-in-view and image-quality skips."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from companion.core.frames import Pose, so3_exp
from companion.core.keyframes import (
    ImageQuality,
    KeyframePolicy,
    KeyframeReason,
    KeyframeSelector,
    image_problem,
    image_quality,
)
from companion.errors import ValidationError

GOOD = ImageQuality(mean=120.0, saturated_fraction=0.01, sharpness=80.0)
S = 1_000_000  # one second in microseconds


def _textured(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.full((240, 320), 140, np.uint8)
    for _ in range(20):
        x, y = rng.integers(0, 300), rng.integers(0, 220)
        cv2.rectangle(img, (int(x), int(y)), (int(x) + 20, int(y) + 15), int(rng.integers(0, 255)), -1)
    return img


def test_image_quality_and_problems():
    policy = KeyframePolicy()
    sharp = _textured()
    q = image_quality(sharp)
    assert 0.0 < q.saturated_fraction < 0.2 and 50 < q.mean < 200
    assert image_problem(q, policy) is None
    blurred = cv2.GaussianBlur(sharp, (0, 0), 6.0)
    qb = image_quality(blurred)
    assert qb.sharpness < q.sharpness / 10
    assert image_problem(qb, policy) is KeyframeReason.IMAGE_BLURRED
    assert image_problem(image_quality(np.zeros((240, 320), np.uint8)), policy) is KeyframeReason.IMAGE_BLACK
    white = np.full((240, 320), 255, np.uint8)
    assert image_problem(image_quality(white), policy) is KeyframeReason.IMAGE_SATURATED
    # BGR and float inputs agree with grey uint8.
    bgr = cv2.cvtColor(sharp, cv2.COLOR_GRAY2BGR)
    assert image_quality(bgr).mean == pytest.approx(q.mean, abs=0.5)
    assert image_quality(sharp.astype(np.float32)).sharpness == pytest.approx(q.sharpness)


def test_image_quality_rejects_bad_input():
    with pytest.raises(ValidationError, match="shape"):
        image_quality(np.zeros((4, 4, 2)))
    bad = np.zeros((8, 8), np.float32)
    bad[1, 1] = np.nan
    with pytest.raises(ValidationError, match="NaN"):
        image_quality(bad)


def test_time_distance_rotation_triggers():
    sel = KeyframeSelector(KeyframePolicy(min_interval_s=0.2, max_interval_s=1.0, min_distance_m=1.0))
    P0 = Pose.identity()
    d = sel.decide(10 * S, P0, 1.0, GOOD)
    assert (d.take, d.reason) == (True, KeyframeReason.FIRST)
    far = Pose(np.eye(3), [5.0, 0.0, 0.0])
    assert sel.decide(10 * S + 100_000, far, 1.0, GOOD).reason is KeyframeReason.TOO_SOON
    assert sel.decide(10 * S + 300_000, P0, 1.0, GOOD).reason is KeyframeReason.NOT_DUE
    d = sel.decide(10 * S + 300_000, Pose(np.eye(3), [0.8, 0.7, 0.0]), 1.0, GOOD)
    assert (d.take, d.reason) == (True, KeyframeReason.DISTANCE)
    assert sel.last_time_usec == 10 * S + 300_000
    base = Pose(np.eye(3), [0.8, 0.7, 0.0])
    turned = Pose(so3_exp([0.0, 0.0, np.radians(6.0)]), base.t)
    slightly = Pose(so3_exp([0.0, 0.0, np.radians(4.0)]), base.t)
    assert sel.decide(10 * S + 600_000, slightly, 1.0, GOOD).reason is KeyframeReason.NOT_DUE
    assert sel.decide(10 * S + 600_000, turned, 1.0, GOOD).reason is KeyframeReason.ROTATION
    d = sel.decide(11 * S + 600_000, turned, 1.0, GOOD)
    assert (d.take, d.reason) == (True, KeyframeReason.INTERVAL)


def test_skips_do_not_move_the_reference():
    sel = KeyframeSelector()
    sel.decide(0, Pose.identity(), 1.0, GOOD)
    assert sel.decide(2 * S, Pose.identity(), 0.0, GOOD).reason is KeyframeReason.NOT_IN_VIEW
    assert sel.decide(2 * S, Pose.identity(), 0.1, GOOD).reason is KeyframeReason.NOT_IN_VIEW
    black = ImageQuality(2.0, 0.0, 0.0)
    assert sel.decide(2 * S, Pose.identity(), 1.0, black).reason is KeyframeReason.IMAGE_BLACK
    assert sel.last_time_usec == 0
    assert sel.decide(2 * S, Pose.identity(), 1.0, GOOD).reason is KeyframeReason.INTERVAL


def test_first_keyframe_waits_for_turbine_and_image():
    sel = KeyframeSelector()
    assert not sel.decide(0, Pose.identity(), 0.0, GOOD).take
    assert not sel.decide(1, Pose.identity(), 1.0, ImageQuality(100.0, 0.0, 0.1)).take
    assert sel.decide(2, Pose.identity(), 1.0, GOOD).reason is KeyframeReason.FIRST
    sel.reset()
    assert sel.decide(3, Pose.identity(), 1.0, GOOD).reason is KeyframeReason.FIRST


def test_time_backwards_and_policy_validation():
    sel = KeyframeSelector()
    sel.decide(5 * S, Pose.identity(), 1.0, GOOD)
    with pytest.raises(ValidationError, match="backwards"):
        sel.decide(4 * S, Pose.identity(), 1.0, GOOD)
    with pytest.raises(ValidationError):
        sel.decide(6 * S, Pose.identity(), float("nan"), GOOD)
    with pytest.raises(ValidationError):
        KeyframePolicy(min_interval_s=2.0, max_interval_s=1.0)
    with pytest.raises(ValidationError):
        KeyframePolicy(min_distance_m=-1.0)


def test_featureless_fog_frame_is_unusable_even_with_sensor_noise():
    rng = np.random.default_rng(0)
    fog = np.clip(205 + rng.integers(-3, 4, (240, 320)), 0, 255).astype(np.uint8)
    q = image_quality(fog)
    assert q.sharpness > KeyframePolicy().min_sharpness  # noise alone passes the blur test
    assert image_problem(q, KeyframePolicy()) is KeyframeReason.IMAGE_FEATURELESS
