"""Skeleton heatmaps: the CNN's labels (sigma 5 px) and priors (sigma 20 px), the paper's recipe.

A heatmap stack is a float32 array of shape (7, H, W), values in 0..1, channels in the order
:data:`CHANNEL_NAMES`: 3 line classes (tower, tower-to-hub, blade) then 4 point classes
(base, top, hub, tip). Each channel is: a 1 at each landmark / along each line, Gaussian blur,
renormalised so its maximum is 1 (an empty channel stays all zero).

A line label is the skeleton segment's projection, whatever the body's apparent width: for a blade, its pitch
axis (hub -> tip), one ridge of sigma 5 px along the axis also when the blade is 60 px wide, the line the active
search (:mod:`companion.core.search`) samples. Where a blade's chord is not centred on its pitch axis (real blades,
and the renderer's detailed style: axis at 25-38 % of the chord), the label stays on the axis, off the silhouette's
middle (``tests/sitl/test_render_label_ridge.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.core.camera import DEFAULT_NEAR_M, CameraIntrinsics, project_points, project_segment, rescale_uv_px
from companion.core.frames import FloatArray, Pose, so3_exp
from companion.core.skeleton import (
    LINE_CLASSES,
    LINES,
    N_LINE_CLASSES,
    N_POINT_CLASSES,
    POINT_CLASSES,
    LineClass,
    PointClass,
    Skeleton,
)
from companion.errors import ValidationError

CHANNEL_NAMES: tuple[str, ...] = tuple(f"line_{c.name.lower()}" for c in LineClass) + tuple(
    f"point_{c.name.lower()}" for c in PointClass
)
N_CHANNELS = N_LINE_CLASSES + N_POINT_CLASSES
LABEL_SIGMA_PX = 5.0
PRIOR_SIGMA_PX = 20.0


def line_channel(c: LineClass) -> int:
    return int(c)


def point_channel(c: PointClass) -> int:
    return N_LINE_CLASSES + int(c)


@dataclass(frozen=True)
class ProjectedSkeleton:
    """The skeleton as seen in one image.

    ``points_uv_px`` (6, 2) pixel positions (NaN when behind the camera); ``points_in_image`` (6,) bool;
    ``lines_uv_px``: for each of the 5 lines, its visible part as an (K, 2) polyline or None.
    ``width_px``/``height_px``: the image these coordinates refer to.
    """

    points_uv_px: FloatArray
    points_in_image: NDArray[np.bool_]
    lines_uv_px: tuple[FloatArray | None, ...]
    width_px: int
    height_px: int

    def visible_fraction(self) -> float:
        """Fraction of lines with a visible part (0 = turbine out of view)."""
        return sum(seg is not None for seg in self.lines_uv_px) / len(self.lines_uv_px)

    def scaled(self, width_px: int, height_px: int) -> ProjectedSkeleton:
        """The same projection in an image resized to ``width_px`` x ``height_px``."""

        def f(uv: FloatArray) -> FloatArray:
            return rescale_uv_px(uv, (self.width_px, self.height_px), (width_px, height_px))

        return ProjectedSkeleton(
            f(self.points_uv_px),
            self.points_in_image.copy(),
            tuple(None if seg is None else f(seg) for seg in self.lines_uv_px),
            width_px,
            height_px,
        )


def project_skeleton(
    cam: CameraIntrinsics, T_world_cam: Pose, skeleton: Skeleton, near_m: float = DEFAULT_NEAR_M
) -> ProjectedSkeleton:
    """Project the 6 points and 5 lines through the camera pose (near-plane and image clipping)."""
    T_cam_world = T_world_cam.inverse()
    pr = project_points(cam, T_cam_world, skeleton.points_ned_m, near_m)
    lines = tuple(
        project_segment(cam, T_cam_world, skeleton.points_ned_m[i], skeleton.points_ned_m[j], near_m) for i, j in LINES
    )
    return ProjectedSkeleton(pr.uv_px, pr.in_image, lines, cam.width_px, cam.height_px)


def projected_from_landmarks(
    points_uv_px: FloatArray, points_visible: NDArray[np.bool_], width_px: int, height_px: int
) -> ProjectedSkeleton:
    """A :class:`ProjectedSkeleton` from 2D landmarks (e.g. labelled photos): lines join the landmarks.

    A line is drawn when both its end landmarks are known (not NaN), even if off-image; it is clipped
    to the image. Landmarks with ``points_visible`` False leave their point channel empty.
    """
    from companion.core.camera import clip_segment_rect

    uv = np.asarray(points_uv_px, dtype=np.float64).reshape(6, 2)
    vis = np.asarray(points_visible, dtype=bool).reshape(6)
    lines: list[FloatArray | None] = []
    for i, j in LINES:
        if np.all(np.isfinite(uv[[i, j]])):
            seg = clip_segment_rect(uv[i], uv[j], -0.5, -0.5, width_px - 0.5, height_px - 0.5)
            lines.append(None if seg is None else np.stack(seg))
        else:
            lines.append(None)
    inside = (
        vis
        & np.all(np.isfinite(uv), axis=1)
        & (np.nan_to_num(uv[:, 0], nan=-1) >= -0.5)
        & (np.nan_to_num(uv[:, 0], nan=-1) <= width_px - 0.5)
        & (np.nan_to_num(uv[:, 1], nan=-1) >= -0.5)
        & (np.nan_to_num(uv[:, 1], nan=-1) <= height_px - 0.5)
    )
    return ProjectedSkeleton(uv, inside, tuple(lines), width_px, height_px)


def _gaussian_max_segment(
    ch: NDArray[np.float32], a: FloatArray, b: FloatArray, sigma_px: float, cutoff: float
) -> None:
    """``ch = max(ch, exp(-d^2 / 2 sigma^2))`` with d the distance to segment a-b, inside its bounding box."""
    H, W = ch.shape
    x0 = max(0, int(np.floor(min(a[0], b[0]) - cutoff)))
    x1 = min(W, int(np.ceil(max(a[0], b[0]) + cutoff)) + 1)
    y0 = max(0, int(np.floor(min(a[1], b[1]) - cutoff)))
    y1 = min(H, int(np.ceil(max(a[1], b[1]) + cutoff)) + 1)
    if x0 >= x1 or y0 >= y1:
        return
    u = np.arange(x0, x1, dtype=np.float32)[None, :]
    v = np.arange(y0, y1, dtype=np.float32)[:, None]
    d = (b - a).astype(np.float32)
    L2 = float(d @ d)
    du0, dv0 = u - np.float32(a[0]), v - np.float32(a[1])
    if L2 > 1e-12:
        t = np.clip((du0 * d[0] + dv0 * d[1]) / np.float32(L2), 0.0, 1.0)
        du, dv = du0 - t * d[0], dv0 - t * d[1]
    else:
        du, dv = du0 + 0 * dv0, dv0 + 0 * du0
    g = np.exp((du * du + dv * dv) * np.float32(-0.5 / (sigma_px * sigma_px)))
    np.maximum(ch[y0:y1, x0:x1], g, out=ch[y0:y1, x0:x1])


def _normalise(ch: NDArray[np.float32]) -> None:
    m = float(ch.max())
    if m > 0.0:
        ch /= m


def render_heatmaps(
    proj: ProjectedSkeleton,
    sigma_px: float = LABEL_SIGMA_PX,
    width_px: int | None = None,
    height_px: int | None = None,
    fast_downsample: int | None = None,
) -> NDArray[np.float32]:
    """Render the (7, H, W) heatmap stack of a projected skeleton.

    Each channel is the Gaussian-blurred image of its landmarks (points) or its visible line parts,
    renormalised to a maximum of 1: computed exactly as ``exp(-d^2 / 2 sigma^2)`` of the distance ``d`` to
    the nearest landmark / line segment of the class (the blur of an ideal, infinitely thin line), so labels
    are sub-pixel accurate and equally bright in every direction.

    Args:
        proj: the projected skeleton (coordinates refer to ``proj.width_px`` x ``proj.height_px``).
        sigma_px: Gaussian sigma in pixels of the output image (5 labels, 20 priors).
        width_px, height_px: output size; default the projection's image size.
        fast_downsample: evaluate at 1/N resolution and upsample bilinearly (for wide priors; None picks N
            so that sigma stays >= 4 px at the lower resolution; 1 = exact).
    Returns:
        float32 array (7, H, W) in 0..1.
    """
    W = proj.width_px if width_px is None else int(width_px)
    H = proj.height_px if height_px is None else int(height_px)
    if W <= 0 or H <= 0:
        raise ValidationError(f"heatmap size must be positive, got {W}x{H}")
    if not sigma_px > 0:
        raise ValidationError(f"sigma_px must be > 0, got {sigma_px}")
    if (proj.width_px, proj.height_px) != (W, H):
        proj = proj.scaled(W, H)
    n = fast_downsample if fast_downsample is not None else max(1, int(sigma_px // 4))
    n = max(1, min(n, W // 8, H // 8))
    if n > 1:
        low = render_heatmaps(proj.scaled(W // n, H // n), sigma_px / n, fast_downsample=1)
        out = np.empty((N_CHANNELS, H, W), dtype=np.float32)
        for c in range(N_CHANNELS):
            out[c] = cv2.resize(low[c], (W, H), interpolation=cv2.INTER_LINEAR)
            _normalise(out[c])
        return out

    out = np.zeros((N_CHANNELS, H, W), dtype=np.float32)
    cutoff = 4.0 * sigma_px
    for seg, cls in zip(proj.lines_uv_px, LINE_CLASSES, strict=True):
        if seg is None or len(seg) < 2:
            continue
        ch = out[line_channel(cls)]
        for k in range(len(seg) - 1):
            _gaussian_max_segment(ch, seg[k], seg[k + 1], sigma_px, cutoff)
    for uv, vis, pcls in zip(proj.points_uv_px, proj.points_in_image, POINT_CLASSES, strict=True):
        if vis:
            _gaussian_max_segment(out[point_channel(pcls)], uv, uv, sigma_px, cutoff)
    for c in range(N_CHANNELS):
        _normalise(out[c])
    return out


#: :func:`affine_perturb`'s default ranges: (translation as a fraction of the width, rotation deg, log scale,
#: shear), the training and evaluation prior error.
PRIOR_AFFINE_RANGES = (0.06, 6.0, 0.08, 0.03)


def affine_perturb(
    proj: ProjectedSkeleton,
    rng: np.random.Generator,
    max_translation_frac: float = PRIOR_AFFINE_RANGES[0],
    max_rotation_deg: float = PRIOR_AFFINE_RANGES[1],
    max_log_scale: float = PRIOR_AFFINE_RANGES[2],
    max_shear: float = PRIOR_AFFINE_RANGES[3],
) -> ProjectedSkeleton:
    """Apply one random 2D affine map (about the image centre) to every landmark and line.

    This is how the paper makes training priors: GPS/IMU-like errors applied to the true landmarks.
    Translation is a fraction of the image width. Visibility is re-evaluated against the image.
    """
    W, H = proj.width_px, proj.height_px
    ang = np.radians(rng.uniform(-max_rotation_deg, max_rotation_deg))
    s = float(np.exp(rng.uniform(-max_log_scale, max_log_scale)))
    sh = rng.uniform(-max_shear, max_shear)
    A = s * np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]]) @ np.array([[1.0, sh], [0.0, 1.0]])
    t = rng.uniform(-max_translation_frac, max_translation_frac, size=2) * W
    c = np.array([(W - 1) / 2.0, (H - 1) / 2.0])
    return apply_affine(proj, A, c + t - A @ c)


def apply_affine(proj: ProjectedSkeleton, A: FloatArray, b: FloatArray) -> ProjectedSkeleton:
    """Map every landmark and line through ``x -> A x + b`` (lines re-clipped to the image)."""
    from companion.core.camera import clip_segment_rect

    W, H = proj.width_px, proj.height_px

    def f(uv: FloatArray) -> FloatArray:
        return uv @ A.T + b

    pts = f(proj.points_uv_px)
    was_front = np.all(np.isfinite(proj.points_uv_px), axis=1)
    inside = was_front & np.nan_to_num(
        (pts[:, 0] >= -0.5) & (pts[:, 0] <= W - 0.5) & (pts[:, 1] >= -0.5) & (pts[:, 1] <= H - 0.5), nan=False
    ).astype(bool)
    lines: list[FloatArray | None] = []
    for seg in proj.lines_uv_px:
        if seg is None:
            lines.append(None)
            continue
        g = f(seg)
        pieces: list[FloatArray] = []
        for k in range(len(g) - 1):
            c = clip_segment_rect(g[k], g[k + 1], -0.5, -0.5, W - 0.5, H - 0.5)
            if c is not None:
                pieces.extend([c[0], c[1]])
        lines.append(np.stack(pieces) if pieces else None)
    return replace(proj, points_uv_px=pts, points_in_image=inside, lines_uv_px=tuple(lines))


def jitter_landmarks(proj: ProjectedSkeleton, rng: np.random.Generator, sigma_px: float) -> ProjectedSkeleton:
    """Shift each of the 6 landmarks and each of the 5 lines by its own Gaussian offset (``sigma_px`` per axis).

    A non-rigid prior error on top of :func:`affine_perturb`'s rigid one: a network trained with it cannot take
    a landmark's position from the prior at this scale and must find it in the image. Lines are re-clipped.
    """
    if sigma_px <= 0.0:
        return proj
    d_pts = rng.normal(0.0, sigma_px, size=proj.points_uv_px.shape)
    d_lines = rng.normal(0.0, sigma_px, size=(len(proj.lines_uv_px), 2))
    shifted = replace(
        proj,
        points_uv_px=proj.points_uv_px + d_pts,
        lines_uv_px=tuple(None if seg is None else seg + d_lines[k] for k, seg in enumerate(proj.lines_uv_px)),
    )
    return apply_affine(shifted, np.eye(2), np.zeros(2))


def perturb_pose(
    T_world_cam: Pose, rng: np.random.Generator, sigma_translation_m: float, sigma_rotation_deg: float
) -> Pose:
    """A GPS/IMU-like 6-DoF error: Gaussian translation (m) and an axis-angle rotation (deg) about the camera."""
    dt = rng.normal(0.0, sigma_translation_m, size=3)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    ang = np.radians(rng.normal(0.0, sigma_rotation_deg))
    return Pose(T_world_cam.R @ so3_exp(axis * ang), T_world_cam.t + dt)


def prior_from_pose(
    cam: CameraIntrinsics,
    T_world_cam: Pose,
    skeleton: Skeleton,
    sigma_px: float = PRIOR_SIGMA_PX,
    width_px: int | None = None,
    height_px: int | None = None,
) -> NDArray[np.float32]:
    """Prior heatmaps (7, H, W) from a (GPS/IMU) camera pose, as they arise in flight."""
    return render_heatmaps(project_skeleton(cam, T_world_cam, skeleton), sigma_px, width_px, height_px)
