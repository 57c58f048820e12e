"""Edge refinement of line correspondences: the CNN finds each body, the image's silhouette centres it.

The CNN's line heatmaps are a few pixels wide at a quarter of the camera's pixel count, and they carry small
biases (a pixel or two) that do not average out over a flight. The bodies the skeleton lines stand for (the
tower, a tapered cone; each blade, a tapered elliptic section around its axis) have silhouettes whose middle
is the axis' projection (exactly in orthographic view, to ``(r / z)^2`` in perspective). So for every line
sample the active search matched, :func:`refine_lines` reads the full-resolution grey image along the same
search normal, finds the pair of intensity edges (gradient maxima) whose separation is the body's expected
image width at that depth and whose middle lies within ``margin_px`` of the CNN's answer, and moves the
sample to that middle. A sample without such a pair (low contrast, occlusion, a body narrower than
``min_width_px``) keeps the CNN's position.

Only the tower and the blades are refined: the tower-top-to-hub line runs through the nacelle box, whose
silhouette middle is not on that line.

Pure: an image and geometry in, refined correspondences out. Pixels are full-resolution camera pixels unless
named ``_hm`` (the heatmap image's).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.core.camera import CameraIntrinsics, rescale_uv_px
from companion.core.frames import FloatArray, Pose
from companion.core.search import Correspondences
from companion.core.skeleton import LINES, TurbineAppearance
from companion.errors import ValidationError, require_finite

#: Line indices (``LINES`` order) whose bodies are refined: the tower (0) and the three blades (2, 3, 4).
REFINED_LINES = (0, 2, 3, 4)


@dataclass(frozen=True)
class EdgeConfig:
    """Edge refinement settings (full-resolution camera pixels).

    ``enabled``: refine line samples at all (default on since v4: nine SITL flights -2 % in position, -6 % in
    attitude; live default flight +13 ms keyframe latency at p50). ``margin_px``: how far the silhouette's middle
    may lie from the CNN's sample. ``width_tolerance``: the edge pair's separation may differ from the body's
    expected width range by this fraction. ``min_contrast``: least grey-level gradient (levels per pixel, 0..255
    image) of each edge. ``min_width_px``: bodies narrower than this in the image are not refined (their two edges
    merge). ``max_width_px``: nor wider ones (too close: the search would be long and the body's middle is then
    better seen by the network). ``blur_sigma_px``: Gaussian smoothing before the gradient. ``step_px``: sampling
    step along the normal. ``consistency_px``: a refined sample whose shift differs from its line's median shift by
    more than this (or 3 robust sigmas of the line's shifts, if larger) keeps the CNN's position.
    ``min_line_samples``: a line is refined only where at least this many of its samples, and half of them, agree.
    """

    enabled: bool = True
    margin_px: float = 4.0
    width_tolerance: float = 0.3
    min_contrast: float = 4.0
    min_width_px: float = 3.0
    max_width_px: float = 120.0
    blur_sigma_px: float = 0.8
    step_px: float = 0.5
    consistency_px: float = 1.5
    min_line_samples: int = 4

    def __post_init__(self) -> None:
        require_finite(
            "edges config",
            [
                self.margin_px,
                self.width_tolerance,
                self.min_contrast,
                self.min_width_px,
                self.max_width_px,
                self.blur_sigma_px,
                self.step_px,
            ],
        )
        checks = [
            ("margin_px", self.margin_px, 0.5, 50.0),
            ("width_tolerance", self.width_tolerance, 0.0, 2.0),
            ("min_contrast", self.min_contrast, 0.0, 255.0),
            ("min_width_px", self.min_width_px, 1.0, 1000.0),
            ("max_width_px", self.max_width_px, 1.0, 2000.0),
            ("blur_sigma_px", self.blur_sigma_px, 0.0, 10.0),
            ("step_px", self.step_px, 0.05, 2.0),
            ("consistency_px", self.consistency_px, 0.1, 50.0),
        ]
        for name, v, lo, hi in checks:
            if not lo <= v <= hi:
                raise ValidationError(f"edges {name} must be within [{lo}, {hi}], got {v}")
        if not 1 <= self.min_line_samples <= 1000:
            raise ValidationError(f"edges min_line_samples must be within [1, 1000], got {self.min_line_samples}")
        if self.max_width_px < self.min_width_px:
            raise ValidationError(
                f"edges max_width_px ({self.max_width_px}) must be at least min_width_px ({self.min_width_px})"
            )


def prepare_gray(rgb: NDArray[np.uint8], config: EdgeConfig) -> NDArray[np.float32]:
    """The (H, W) float32 grey image (0..255) the refinement reads, smoothed by ``blur_sigma_px``."""
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    if config.blur_sigma_px > 0.0:
        gray = cv2.GaussianBlur(gray, (0, 0), config.blur_sigma_px)
    return gray


def body_width_range_m(
    appearance: TurbineAppearance,
    points_ned_m: FloatArray,
    line_index: NDArray[np.integer],
    world_ned_m: FloatArray,
) -> FloatArray:
    """(M, 2) least and greatest silhouette width (m) of the body at each line sample.

    ``points_ned_m`` (6, 3): the skeleton's points; ``line_index`` (M,) and ``world_ned_m`` (M, 3): the
    samples. The tower is a cone from its base to its top diameter (any view shows the diameter). A blade
    is an elliptic section whose chord tapers from root to tip; depending on the view it shows anything
    from its thickness (taken as 15 % of the chord) to its chord. Other lines get NaN (not refined).
    """
    a = appearance
    li = np.asarray(line_index).reshape(-1)
    X = np.asarray(world_ned_m, dtype=np.float64).reshape(-1, 3)
    out = np.full((len(li), 2), np.nan)
    for k, (i, j) in enumerate(LINES):
        m = li == k
        if not m.any() or k not in REFINED_LINES:
            continue
        p0, p1 = points_ned_m[i], points_ned_m[j]
        d = p1 - p0
        f = np.clip(((X[m] - p0) @ d) / max(float(d @ d), 1e-12), 0.0, 1.0)
        if k == 0:
            w = a.tower_base_diameter_m + (a.tower_top_diameter_m - a.tower_base_diameter_m) * f
            out[m] = np.stack([w, w], axis=1)
        else:
            chord = a.blade_root_chord_m + (a.blade_tip_chord_m - a.blade_root_chord_m) * f
            out[m] = np.stack([0.15 * chord, chord], axis=1)
    return out


def body_max_width_m(appearance: TurbineAppearance) -> FloatArray:
    """(5,) the widest silhouette (m) of each line's body (``LINES`` order): tower base, nacelle, blade root."""
    a = appearance
    nacelle = max(a.nacelle_height_m, a.nacelle_width_m)
    blade = a.blade_root_chord_m
    return np.array([a.tower_base_diameter_m, nacelle, blade, blade, blade])


def _segment_distance(p: FloatArray, a: FloatArray, b: FloatArray) -> FloatArray:
    """(N,) distance of the points ``p`` (N, 2) from the segment ``a``-``b``."""
    d = b - a
    t = np.clip(((p - a) @ d) / max(float(d @ d), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * d), axis=1)


def ambiguous_samples(
    cam: CameraIntrinsics,
    T_world_cam: Pose,
    points_ned_m: FloatArray,
    line_index: NDArray[np.integer],
    world_ned_m: FloatArray,
    max_width_m: FloatArray,
    margin_px: float,
) -> NDArray[np.bool_]:
    """(M,) line samples whose silhouette could be confused with another body's.

    A sample is ambiguous when another skeleton line (not sharing its endpoints) passes within the two bodies'
    half widths plus ``margin_px`` of it in the image at ``T_world_cam`` (``max_width_m`` (5,) from
    :func:`body_max_width_m`), and near the hub where the blades and the nacelle meet. There, an edge pair of the
    right width may be the other body (the blade pointing down in front of the tower is the usual case), so
    such samples keep the network's position. Pinhole geometry (no distortion): this is a margin, not a
    measurement.
    """
    li = np.asarray(line_index).reshape(-1)
    X = np.asarray(world_ned_m, dtype=np.float64).reshape(-1, 3)
    out = np.zeros(len(li), dtype=bool)
    if len(li) == 0:
        return out
    T_cw = T_world_cam.inverse()
    f = 0.5 * (cam.fx_px + cam.fy_px)
    near = 0.1
    focal, centre = np.array([cam.fx_px, cam.fy_px]), np.array([cam.cx_px, cam.cy_px])

    def pinhole(Xc: FloatArray, z: FloatArray) -> FloatArray:
        return Xc[..., :2] / z[..., None] * focal + centre

    Xc = T_cw.apply(X)
    z = np.maximum(Xc[:, 2], near)
    uv = pinhole(Xc, z)
    Pc = T_cw.apply(np.asarray(points_ned_m, dtype=np.float64))
    for k2, (i2, j2) in enumerate(LINES):
        a, b = Pc[i2], Pc[j2]
        if a[2] < near and b[2] < near:
            continue
        if a[2] < near or b[2] < near:  # clip to the near plane
            t = (near - a[2]) / (b[2] - a[2])
            cut = a + t * (b - a)
            a, b = (cut, b) if a[2] < near else (a, cut)
        a2, b2 = pinhole(a, a[2]), pinhole(b, b[2])
        for k, (i, j) in enumerate(LINES):
            m = li == k
            if k == k2 or not m.any():
                continue
            reach = 0.5 * (max_width_m[k] + max_width_m[k2]) * f / z[m] + margin_px
            if {i, j} & {i2, j2}:  # lines that meet (at the hub, the tower top): only near the joint
                joint = Pc[({i, j} & {i2, j2}).pop()]
                if joint[2] < near:
                    continue
                d = np.linalg.norm(uv[m] - pinhole(joint, joint[2]), axis=1)
            else:
                d = _segment_distance(uv[m], a2, b2)
            out[np.flatnonzero(m)[d < reach]] = True
    return out


def refine_lines(
    gray: NDArray[np.float32],
    cam: CameraIntrinsics,
    cam_hm: CameraIntrinsics,
    corr: Correspondences,
    T_world_cam: Pose,
    width_range_m: FloatArray,
    config: EdgeConfig,
) -> tuple[Correspondences, NDArray[np.bool_]]:
    """Move each line sample to the middle of its body's silhouette where one is found.

    ``gray`` (H, W) from :func:`prepare_gray` at the camera's resolution ``cam``; ``corr`` in heatmap pixels
    (``cam_hm``); ``T_world_cam`` the pose the correspondences were associated at (for the depths);
    ``width_range_m`` (M, 2) from :func:`body_width_range_m` (NaN rows: not refined). Returns the
    correspondences with refined ``line_uv_px`` and an (M,) mask of the samples that were moved.
    """
    m = corr.n_lines
    refined = np.zeros(m, dtype=bool)
    if not config.enabled or m == 0:
        return corr, refined
    if gray.shape != (cam.height_px, cam.width_px):
        raise ValidationError(
            f"edge refinement: image is {gray.shape[1]}x{gray.shape[0]}, camera is {cam.width_px}x{cam.height_px}"
        )
    X = np.asarray(corr.line_world_ned_m, dtype=np.float64).reshape(-1, 3)
    z = T_world_cam.inverse().apply(X)[:, 2]
    f = 0.5 * (cam.fx_px + cam.fy_px)
    wr = np.asarray(width_range_m, dtype=np.float64).reshape(-1, 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        w_lo = wr[:, 0] * f / z * (1.0 - config.width_tolerance)
        w_hi = wr[:, 1] * f / z * (1.0 + config.width_tolerance)
    ok = np.isfinite(w_lo) & np.isfinite(w_hi) & (z > 0.0)
    ok &= (w_hi >= config.min_width_px) & (w_hi <= config.max_width_px)
    w_lo = np.maximum(w_lo, config.min_width_px)
    rows = np.flatnonzero(ok)
    if len(rows) == 0:
        return corr, refined

    size, size_hm = (cam.width_px, cam.height_px), (cam_hm.width_px, cam_hm.height_px)
    c = rescale_uv_px(np.asarray(corr.line_uv_px, dtype=np.float64)[rows], size_hm, size)
    n = np.asarray(corr.line_normal_px, dtype=np.float64)[rows]
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    half = 0.5 * float(np.max(w_hi[rows])) + config.margin_px + 2.0 * config.step_px
    s = np.arange(-half, half + 0.5 * config.step_px, config.step_px)
    P = c[:, None, :] + s[None, :, None] * n[:, None, :]
    prof = cv2.remap(
        gray,
        P[..., 0].astype(np.float32),
        P[..., 1].astype(np.float32),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=np.nan,
    )
    g = np.abs(np.gradient(prof.astype(np.float64), config.step_px, axis=1))
    g[~np.isfinite(g)] = 0.0
    # local maxima of |gradient| above the contrast threshold, refined to sub-sample by a parabola
    mid, lft, rgt = g[:, 1:-1], g[:, :-2], g[:, 2:]
    peak = (mid >= lft) & (mid > rgt) & (mid >= config.min_contrast)
    k_top = 6
    val = np.where(peak, mid, 0.0)
    order = np.argsort(-val, axis=1)[:, :k_top]
    a_pk = np.take_along_axis(val, order, axis=1)  # (R, K), 0 where no peak
    den = np.take_along_axis(lft - 2.0 * mid + rgt, order, axis=1)
    num = np.take_along_axis(lft - rgt, order, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        delta = np.where(den < 0.0, np.clip(0.5 * num / den, -0.5, 0.5), 0.0)
    pos = s[1:-1][order] + delta * config.step_px  # (R, K) px along the normal
    # every pair of peaks: separation within the expected width, middle within the margin
    ii, jj = np.triu_indices(k_top, 1)
    pa, pb = pos[:, ii], pos[:, jj]
    width = np.abs(pb - pa)
    middle = 0.5 * (pa + pb)
    valid = (a_pk[:, ii] > 0.0) & (a_pk[:, jj] > 0.0)
    valid &= (width >= w_lo[rows, None]) & (width <= w_hi[rows, None]) & (np.abs(middle) <= config.margin_px)
    score = np.where(valid, a_pk[:, ii] + a_pk[:, jj], -np.inf)
    best = np.argmax(score, axis=1)
    found = np.isfinite(score[np.arange(len(rows)), best])
    if not found.any():
        return corr, refined
    shift = middle[np.arange(len(rows)), best]
    # One line's samples share the network's offset (it varies slowly along the line): a sample whose shift
    # disagrees with the rest of its line took a wrong pair (an occluding body, a background edge).
    li = np.asarray(corr.line_index)[rows]
    for k in np.unique(li[found]):
        mk = found & (li == k)
        med = float(np.median(shift[mk]))
        mad = float(np.median(np.abs(shift[mk] - med)))
        found[mk] &= np.abs(shift[mk] - med) <= max(config.consistency_px, 3.0 * 1.4826 * mad)
        # too few agreeing samples: no evidence that the pair is the body rather than a coincidence
        n_line = int(np.sum(np.asarray(corr.line_index) == k))
        if int(found[mk].sum()) < max(config.min_line_samples, 0.5 * n_line):
            found[mk] = False
    new_full = c + shift[:, None] * n
    uv = np.asarray(corr.line_uv_px, dtype=np.float64).copy()
    sel = rows[found]
    uv[sel] = rescale_uv_px(new_full[found], size, size_hm)
    refined[sel] = True
    return replace(corr, line_uv_px=uv), refined
