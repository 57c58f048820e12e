"""Active search (paper III-C): 2D-3D correspondences between the CNN heatmaps and the projected skeleton.

The skeleton is projected through the current camera pose estimate ``T_world_cam``:

- **Points.** Each of the 6 model points is projected; the circular window of radius ``r^P`` around its
  projection is searched in its class channel; the largest value, if above ``lambda^P``, is the
  correspondence (refined to sub-pixel by a parabola through the 3x3 neighbourhood, per axis). The three
  blade tips share one class: each tip searches its own window, and when two tips claim the same peak
  the tip whose projection is nearer keeps it.
- **Lines.** Points sampled along each line (``s^t``, ``s^h``, ``s^b`` interior points) are projected;
  from each, ``k^L`` values are sampled bilinearly over a length ``a^L`` perpendicular to the projected
  line (all samples of all lines in one vectorised call); the largest value, if above ``lambda^L``, is
  the correspondence (sub-pixel by a parabola along the search line). The perpendicular is taken from the
  local image tangent of the 3D line at the sample, which for a pinhole camera is exactly the direction
  through the projected (near-plane clipped) end points, and stays right under lens distortion.

Two guards beyond the paper keep slopes and ambiguous ridges out of the graph (both configurable):

- ``require_local_max``: a maximum on the rim of the search region whose outside neighbour is higher is
  a slope of a peak lying outside the region, not the peak: no correspondence.
- ``line_max_angle_deg``: the heatmap ridge found must cross the search line within this angle of
  perpendicular (from the heatmap's Hessian at the found point). When the ridge runs nearly along the
  search (a large rotation error), the maximum's position along it is arbitrary: no correspondence.
  Also lines whose projection is shorter than ``min_line_length_px`` (seen end-on) are not searched.

Coordinates are ``uv_px`` with pixel centres at integers (see :mod:`companion.core.camera`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from enum import Enum
from typing import TypeAlias

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import map_coordinates

from companion.core.camera import CameraIntrinsics, project_camera_points
from companion.core.frames import FloatArray, Pose
from companion.core.heatmaps import N_CHANNELS
from companion.core.skeleton import LINE_CLASSES, N_LINE_CLASSES, POINT_CLASSES, PointClass, Skeleton
from companion.errors import ValidationError, require_finite

log = logging.getLogger(__name__)

IntArray: TypeAlias = NDArray[np.int64]

#: Spacing in pixels of the finite differences giving the heatmap Hessian for the ridge-angle check.
_HESSIAN_STEP_PX = 2.0


class Occlusion(Enum):
    """Which line samples the search drops where one body of the turbine covers another in the image
    (:mod:`companion.core.occlusion`; ``[search] occlusion``)."""

    #: Drop none (the paper's search).
    KEEP = "keep"
    #: Drop the samples behind a nearer body (the tower behind the blade parked pointing down): the network
    #: marks the nearer body there, a few pixels off the hidden one's axis.
    HIDDEN = "hidden"
    #: Also drop the nearer body's samples in front of the other: its outline is seen against the other
    #: body's, and the network's two answers there are not independent.
    BOTH = "both"


@dataclass(frozen=True)
class SearchConfig:
    """Active-search settings (the paper's symbols in comments); pixels refer to the heatmap image."""

    point_radius_px: float = 12.0  # r^P, circular window
    point_threshold: float = 0.3  # lambda^P
    line_search_length_px: float = 30.0  # a^L, total length of the perpendicular search
    line_samples: int = 31  # k^L
    line_threshold: float = 0.3  # lambda^L
    #: Samples per line (s^t, s^h, s^b): dense enough that a close partial view (15 m from a 78 m tower)
    #: still holds several samples of each visible line.
    s_tower: int = 30
    s_hub: int = 3
    s_blade: int = 20
    subpixel: bool = True
    min_depth_m: float = 0.5
    #: Reject maxima on the rim of the search region that are slopes of a peak outside it.
    require_local_max: bool = True
    #: Lines whose local projected length is shorter than this are not searched (direction undefined).
    min_line_length_px: float = 4.0
    #: Reject line matches whose heatmap ridge crosses the search line more than this far from perpendicular.
    line_max_angle_deg: float = 70.0
    #: Two tips whose measured peaks are closer than this claim the same peak.
    tip_merge_px: float = 2.0
    #: Point classes searched (of ``base``, ``top``, ``hub``, ``tip``); the lines are always searched. The tower
    #: base and top are left out by default: the shipped network places them 7-9 px RMS off their true
    #: projections with a consistent bias (the base at the corners where the tower meets the ground, the top
    #: inside the nacelle), which no robust kernel removes, while hub and tips are within 3-6 px. Without
    #: them, every offline SITL flight is better in position (4-13 %). Add them back for a network that finds
    #: them.
    point_classes: tuple[str, ...] = ("hub", "tip")
    #: Where one body covers another in the image at the search pose: which line samples are dropped. Over
    #: nine offline SITL flights with v1, against ``keep``: ``both`` -18 % position error (geometric mean),
    #: -13 % attitude, estimates sent 53 % of the time instead of 40 %; ``hidden`` -10 %, -17 %, 43 %.
    occlusion: Occlusion = Occlusion.BOTH
    #: Image distance (px) beyond a body's half width within which another body's sample counts as covered.
    occlusion_margin_px: float = 2.0
    #: The first association of a keyframe, at its predicted pose, searches this many sigmas of the prediction's
    #: uncertainty projected into the image (:func:`window_for_uncertainty`; None: the fixed windows above
    #: always). A first lock from several metres and degrees, or a re-lock after a GNSS step, then finds the
    #: turbine where the fixed windows (a few decimetres at 20 m) would not; while tracking, the prediction is
    #: good to centimetres and the fixed windows apply. The later associations, at fits, use the fixed ones.
    window_sigmas: float | None = 3.0
    #: ... up to this half width (px): beyond it a window would take in a neighbouring blade or the other
    #: side of the tower (heatmap pixels; a fifth of the default 320 px heatmap).
    max_window_half_px: float = 60.0

    def __post_init__(self) -> None:
        require_finite(
            "search config",
            [
                self.point_radius_px,
                self.point_threshold,
                self.line_search_length_px,
                self.line_threshold,
                self.min_depth_m,
                self.min_line_length_px,
                self.line_max_angle_deg,
                self.tip_merge_px,
                self.occlusion_margin_px,
            ],
        )
        if not 0.5 <= self.point_radius_px <= 200.0:
            raise ValidationError(
                f"search point_radius_px must be within [0.5, 200], got {self.point_radius_px}"
            )
        if not 1.0 <= self.line_search_length_px <= 400.0:
            raise ValidationError(
                f"search line_search_length_px must be within [1, 400], got {self.line_search_length_px}"
            )
        if not 3 <= self.line_samples <= 1001:
            raise ValidationError(f"search line_samples must be within [3, 1001], got {self.line_samples}")
        for name, v in (("point_threshold", self.point_threshold), ("line_threshold", self.line_threshold)):
            if not 0.0 <= v < 1.0:
                raise ValidationError(f"search {name} must be within [0, 1), got {v}")
        if self.min_depth_m <= 0.0:
            raise ValidationError(f"search min_depth_m must be positive, got {self.min_depth_m}")
        if not 0.0 < self.line_max_angle_deg <= 90.0:
            raise ValidationError(
                f"search line_max_angle_deg must be within (0, 90], got {self.line_max_angle_deg}"
            )
        if self.window_sigmas is not None and not (math.isfinite(self.window_sigmas) and self.window_sigmas > 0.0):
            raise ValidationError(f"search window_sigmas must be positive, got {self.window_sigmas}")
        if not (math.isfinite(self.max_window_half_px) and 1.0 <= self.max_window_half_px <= 200.0):
            raise ValidationError(f"search max_window_half_px must be within [1, 200], got {self.max_window_half_px}")
        if not 0.0 <= self.occlusion_margin_px <= 50.0:
            raise ValidationError(
                f"search occlusion_margin_px must be within [0, 50], got {self.occlusion_margin_px}"
            )
        names = {c.name.lower() for c in PointClass}
        bad = [c for c in self.point_classes if c not in names]
        if bad or len(set(self.point_classes)) != len(self.point_classes):
            raise ValidationError(
                f"search point_classes must be distinct names among {sorted(names)}, got {list(self.point_classes)}"
            )
        for name, s in (("s_tower", self.s_tower), ("s_hub", self.s_hub), ("s_blade", self.s_blade)):
            if not 0 <= s <= 1000:
                raise ValidationError(f"search {name} must be within [0, 1000], got {s}")


@dataclass(frozen=True)
class Correspondences:
    """2D-3D correspondences of one keyframe: N point matches and M line-sample matches.

    Points: ``point_index`` (N,) skeleton point index 0..5; ``point_world_ned_m`` (N, 3);
    ``point_pred_uv_px`` (N, 2) projection through the search pose; ``point_uv_px`` (N, 2) measured heatmap
    peak; ``point_score`` (N,) heatmap value at the peak pixel.
    Lines: ``line_index`` (M,) line index 0..4 (``LINES`` order); ``line_world_ned_m`` (M, 3) the sampled
    model point; ``line_pred_uv_px`` (M, 2); ``line_uv_px`` (M, 2) measured; ``line_normal_px`` (M, 2) unit
    search direction (perpendicular to the projected line); ``line_score`` (M,); ``line_ambiguous`` (M,) or
    None (not known): the samples where another body's projection passes near (see
    :func:`companion.core.edges.ambiguous_samples`), whose response may be that body's.
    """

    point_index: IntArray
    point_world_ned_m: FloatArray
    point_pred_uv_px: FloatArray
    point_uv_px: FloatArray
    point_score: FloatArray
    line_index: IntArray
    line_world_ned_m: FloatArray
    line_pred_uv_px: FloatArray
    line_uv_px: FloatArray
    line_normal_px: FloatArray
    line_score: FloatArray
    line_ambiguous: NDArray[np.bool_] | None = None

    @property
    def n_points(self) -> int:
        return int(len(self.point_index))

    @property
    def n_lines(self) -> int:
        return int(len(self.line_index))

    def subset(self, keep_points: NDArray[np.bool_], keep_lines: NDArray[np.bool_]) -> Correspondences:
        """The point matches where ``keep_points`` (N,) and the line matches where ``keep_lines`` (M,) is true."""
        p, q = np.asarray(keep_points, dtype=bool), np.asarray(keep_lines, dtype=bool)
        a = np.asarray
        return Correspondences(
            a(self.point_index)[p],
            a(self.point_world_ned_m)[p],
            a(self.point_pred_uv_px)[p],
            a(self.point_uv_px)[p],
            a(self.point_score)[p],
            a(self.line_index)[q],
            a(self.line_world_ned_m)[q],
            a(self.line_pred_uv_px)[q],
            a(self.line_uv_px)[q],
            a(self.line_normal_px)[q],
            a(self.line_score)[q],
            None if self.line_ambiguous is None else a(self.line_ambiguous)[q],
        )

    @staticmethod
    def empty() -> Correspondences:
        z2, z3, z1, zi = np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, dtype=np.int64)
        return Correspondences(
            zi, z3, z2, z2.copy(), z1, zi.copy(), z3.copy(), z2.copy(), z2.copy(), z2.copy(), z1.copy()
        )


def validate_heatmaps(heatmaps: np.ndarray, cam: CameraIntrinsics) -> NDArray[np.float32]:
    """The heatmap stack as contiguous float32 (7, H, W) matching ``cam``; ValidationError otherwise."""
    if not isinstance(heatmaps, np.ndarray):
        raise ValidationError(f"heatmaps must be a numpy array, got {type(heatmaps).__name__}")
    expected = (N_CHANNELS, cam.height_px, cam.width_px)
    if heatmaps.shape != expected:
        raise ValidationError(
            f"heatmaps must have shape {expected} (channels, H, W) for the {cam.width_px}x{cam.height_px} "
            f"camera, got {heatmaps.shape}"
        )
    if not np.issubdtype(heatmaps.dtype, np.floating):
        raise ValidationError(f"heatmaps must be floating point, got dtype {heatmaps.dtype}")
    h = np.ascontiguousarray(heatmaps, dtype=np.float32)
    finite = np.isfinite(h)
    if not finite.all():
        bad = np.count_nonzero(~finite)
        chans = sorted({int(c) for c in np.nonzero(~finite)[0]})
        raise ValidationError(f"heatmaps contain {bad} NaN/inf values (channels {chans})")
    return h


def find_correspondences(
    heatmaps: np.ndarray, cam: CameraIntrinsics, T_world_cam: Pose, skeleton: Skeleton, config: SearchConfig
) -> Correspondences:
    """Active search of the skeleton projected through ``T_world_cam`` in a (7, H, W) heatmap stack.

    Args:
        heatmaps: float (7, H, W), channels in :data:`companion.core.heatmaps.CHANNEL_NAMES` order.
        cam: intrinsics of the heatmap image (W x H; pass ``cam.scaled(W, H)`` for a resized image).
        T_world_cam: the camera pose estimate the search starts from.
        skeleton: the turbine skeleton (world NED); line sample counts come from ``config``.
        config: search settings.
    Raises:
        ValidationError: wrong shape or dtype, or NaN/inf in the heatmaps.
    """
    heat = validate_heatmaps(heatmaps, cam)
    T_cam_world = T_world_cam.inverse()
    pts = _search_points(heat, cam, T_cam_world, skeleton, config)
    lines = _search_lines(heat, cam, T_cam_world, skeleton, config)
    return Correspondences(*pts, *lines)


# ---- points ---------------------------------------------------------------------------------------
def _parabola_offset(left: FloatArray, centre: FloatArray, right: FloatArray) -> FloatArray:
    """Vertex offset (in samples, within [-0.5, 0.5]) of the parabola through three equally spaced values."""
    den = left - 2.0 * centre + right
    with np.errstate(divide="ignore", invalid="ignore"):
        off = np.where(den < 0.0, 0.5 * (left - right) / den, 0.0)
    return np.clip(np.nan_to_num(off), -0.5, 0.5)


def _search_points(
    heat: NDArray[np.float32], cam: CameraIntrinsics, T_cam_world: Pose, skeleton: Skeleton, cfg: SearchConfig
) -> tuple[IntArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    H, W = heat.shape[1:]
    world = skeleton.points_ned_m
    proj = project_camera_points(cam, T_cam_world.apply(world), cfg.min_depth_m)
    r = cfg.point_radius_px
    near_image = proj.in_front & cam.in_image(np.nan_to_num(proj.uv_px, nan=-1e9), margin_px=r)
    wanted = {int(PointClass[c.upper()]) for c in cfg.point_classes}
    near_image &= np.array([int(c) in wanted for c in POINT_CLASSES])
    idx = np.nonzero(near_image)[0].astype(np.int64)
    if len(idx) == 0:
        e = Correspondences.empty()
        return e.point_index, e.point_world_ned_m, e.point_pred_uv_px, e.point_uv_px, e.point_score
    uv = proj.uv_px[idx]
    classes = np.array([int(c) for c in POINT_CLASSES])[idx]
    chan = N_LINE_CLASSES + classes

    # Window pixels: every integer pixel within r of the (sub-pixel) prediction, gathered at once.
    R = int(np.ceil(r)) + 1
    d = np.arange(-R, R + 1)
    dy, dx = (a.ravel() for a in np.meshgrid(d, d, indexing="ij"))
    c0 = np.rint(uv).astype(np.int64)
    px = c0[:, 0:1] + dx[None, :]
    py = c0[:, 1:2] + dy[None, :]
    inside = (px >= 0) & (px < W) & (py >= 0) & (py < H)
    inside &= (px - uv[:, 0:1]) ** 2 + (py - uv[:, 1:2]) ** 2 <= r * r
    vals = heat[chan[:, None], np.clip(py, 0, H - 1), np.clip(px, 0, W - 1)].astype(np.float64)
    vals = np.where(inside, vals, -np.inf)
    rows = np.arange(len(idx))
    k = np.argmax(vals, axis=1)
    score = vals[rows, k]
    pu, pv = px[rows, k], py[rows, k]
    found = score > cfg.point_threshold

    # 3x3 neighbourhood of each peak (NaN outside the image): local-max test and sub-pixel refinement.
    o = np.array([-1, 0, 1])
    nx = pu[:, None, None] + o[None, None, :]
    ny = pv[:, None, None] + o[None, :, None]
    nx, ny = np.broadcast_arrays(nx, ny)
    n_ok = (nx >= 0) & (nx < W) & (ny >= 0) & (ny < H)
    n = heat[chan[:, None, None], np.clip(ny, 0, H - 1), np.clip(nx, 0, W - 1)].astype(np.float64)
    n = np.where(n_ok, n, np.nan)  # (N, 3 rows v, 3 cols u)
    found &= n_ok[:, 1, 1]  # a peak outside the image is no peak
    if cfg.require_local_max:
        found &= score >= np.max(np.where(n_ok, n, -np.inf).reshape(len(idx), 9), axis=1)
    meas = np.stack([pu, pv], axis=1).astype(np.float64)
    if cfg.subpixel:
        cx = n[:, 1, 1]
        lx, rx, ly, ry = n[:, 1, 0], n[:, 1, 2], n[:, 0, 1], n[:, 2, 1]
        okx = np.isfinite(lx) & np.isfinite(rx)
        oky = np.isfinite(ly) & np.isfinite(ry)
        meas[:, 0] += np.where(okx, _parabola_offset(np.nan_to_num(lx), cx, np.nan_to_num(rx)), 0.0)
        meas[:, 1] += np.where(oky, _parabola_offset(np.nan_to_num(ly), cx, np.nan_to_num(ry)), 0.0)

    found &= ~_tip_duplicates(classes, uv, meas, found, cfg.tip_merge_px)
    keep = np.nonzero(found)[0]
    return idx[keep], world[idx[keep]].copy(), uv[keep], meas[keep], score[keep]


def _tip_duplicates(
    classes: IntArray, pred: FloatArray, meas: FloatArray, found: NDArray[np.bool_], merge_px: float
) -> NDArray[np.bool_]:
    """Mask of tip matches that lose a shared peak to a tip whose prediction is nearer to it."""
    drop = np.zeros(len(classes), dtype=bool)
    tips = np.nonzero(found & (classes == int(PointClass.TIP)))[0]
    dist = np.linalg.norm(meas - pred, axis=1)
    for a_pos, a in enumerate(tips):  # at most 3 tips: 3 pairs
        for b in tips[a_pos + 1 :]:
            if np.linalg.norm(meas[a] - meas[b]) < merge_px:
                drop[b if dist[a] <= dist[b] else a] = True
    return drop


# ---- lines ----------------------------------------------------------------------------------------
def _search_lines(
    heat: NDArray[np.float32], cam: CameraIntrinsics, T_cam_world: Pose, skeleton: Skeleton, cfg: SearchConfig
) -> tuple[IntArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    sk = dataclasses.replace(skeleton, s_tower=cfg.s_tower, s_hub=cfg.s_hub, s_blade=cfg.s_blade)
    world, line_idx, _ = sk.line_samples()
    e = Correspondences.empty()
    empty = (
        e.line_index,
        e.line_world_ned_m,
        e.line_pred_uv_px,
        e.line_uv_px,
        e.line_normal_px,
        e.line_score,
    )
    if len(world) == 0:
        return empty
    line_idx = line_idx.astype(np.int64)
    pc = T_cam_world.apply(world)
    proj = project_camera_points(cam, pc, cfg.min_depth_m)
    ok = proj.in_image.copy()
    if not np.any(ok):
        return empty

    # Local image tangent d(uv)/ds of each line (s = 0 at its start, 1 at its end) at each sample.
    ends = sk.line_endpoints_ned_m
    dir_cam = (ends[:, 1] - ends[:, 0]) @ T_cam_world.R.T  # (5, 3)
    dc = dir_cam[line_idx]
    z = np.where(ok, pc[:, 2], 1.0)
    xy = pc[:, :2] / z[:, None]
    dxy = (dc[:, :2] * z[:, None] - pc[:, :2] * dc[:, 2:3]) / (z * z)[:, None]
    ndxy = np.linalg.norm(dxy, axis=1)
    ok &= ndxy > 1e-12
    eps = np.where(ok, 1e-4 / np.maximum(ndxy, 1e-12), 0.0)[:, None]
    sel = np.nonzero(ok)[0]
    tangent = np.zeros_like(xy)
    if len(sel):
        fwd = cam.distort_normalized(xy[sel] + eps[sel] * dxy[sel])
        back = cam.distort_normalized(xy[sel] - eps[sel] * dxy[sel])
        tangent[sel] = (fwd - back) / (2.0 * eps[sel])
    length_px = np.linalg.norm(tangent, axis=1)
    ok &= length_px >= cfg.min_line_length_px
    sel = np.nonzero(ok)[0]
    if len(sel) == 0:
        return empty
    q = proj.uv_px[sel]
    t_dir = tangent[sel] / length_px[sel, None]
    normal = np.stack([-t_dir[:, 1], t_dir[:, 0]], axis=1)
    chan = np.array([int(c) for c in LINE_CLASSES])[line_idx[sel]]

    # k^L samples over a^L, plus one beyond each end for the local-maximum test: one bilinear call.
    k = cfg.line_samples
    step = cfg.line_search_length_px / (k - 1)
    offs = (np.arange(-1, k + 1) - (k - 1) / 2.0) * step  # (k + 2,)
    su = q[:, 0:1] + offs[None, :] * normal[:, 0:1]
    sv = q[:, 1:2] + offs[None, :] * normal[:, 1:2]
    sc = np.broadcast_to(chan[:, None], su.shape)
    prof = _bilinear(heat, sc, sv, su)  # (M', k + 2)
    inner = prof[:, 1:-1]
    j = np.argmax(inner, axis=1)
    rows = np.arange(len(sel))
    score = inner[rows, j]
    left, centre, right = prof[rows, j], prof[rows, j + 1], prof[rows, j + 2]
    found = score > cfg.line_threshold
    if cfg.require_local_max:
        found &= (centre >= left) & (centre >= right)
    t = offs[j + 1] + (_parabola_offset(left, centre, right) * step if cfg.subpixel else 0.0)
    meas = q + t[:, None] * normal
    found &= _ridge_crosses_search(heat, chan, meas, normal, cfg.line_max_angle_deg)
    keep = np.nonzero(found)[0]
    s = sel[keep]
    return line_idx[s], world[s].copy(), q[keep], meas[keep], normal[keep], score[keep]


def _bilinear(heat: NDArray[np.float32], chan: np.ndarray, v: FloatArray, u: FloatArray) -> FloatArray:
    """Bilinear samples of channels ``chan`` at (u, v) (any equal shapes); zero outside the image."""
    coords = np.stack([np.asarray(chan, dtype=np.float64).ravel(), v.ravel(), u.ravel()])
    out = map_coordinates(heat, coords, order=1, mode="grid-constant", cval=0.0, prefilter=False)
    return np.asarray(out, dtype=np.float64).reshape(u.shape)


def _ridge_crosses_search(
    heat: NDArray[np.float32], chan: np.ndarray, uv: FloatArray, normal: FloatArray, max_angle_deg: float
) -> NDArray[np.bool_]:
    """Whether the heatmap ridge at ``uv`` crosses the search direction within ``max_angle_deg`` of perpendicular.

    With the heatmap Hessian ``Hs`` at the found point and its most negative eigenvalue ``l1`` (curvature
    across the ridge), a ridge crossed at angle ``a`` from its normal gives ``n^T Hs n ~ l1 cos^2 a``.
    Flat neighbourhoods (no measurable curvature) pass: the test only rejects what it can see.
    """
    if max_angle_deg >= 90.0 or len(uv) == 0:
        return np.ones(len(uv), dtype=bool)
    h = _HESSIAN_STEP_PX
    o = np.array([-h, 0.0, h])
    gu = uv[:, 0, None, None] + o[None, None, :]
    gv = uv[:, 1, None, None] + o[None, :, None]
    gu, gv = np.broadcast_arrays(gu, gv)
    f = _bilinear(heat, np.broadcast_to(chan[:, None, None], gu.shape), gv, gu)  # (M, 3 rows v, 3 cols u)
    fuu = f[:, 1, 2] - 2.0 * f[:, 1, 1] + f[:, 1, 0]
    fvv = f[:, 2, 1] - 2.0 * f[:, 1, 1] + f[:, 0, 1]
    fuv = (f[:, 2, 2] - f[:, 2, 0] - f[:, 0, 2] + f[:, 0, 0]) / 4.0
    l1 = 0.5 * (fuu + fvv) - np.sqrt((0.5 * (fuu - fvv)) ** 2 + fuv**2)
    cn = normal[:, 0] ** 2 * fuu + 2.0 * normal[:, 0] * normal[:, 1] * fuv + normal[:, 1] ** 2 * fvv
    flat = l1 > -1e-4 * np.maximum(f[:, 1, 1], 1e-6)
    cos2 = np.cos(np.radians(max_angle_deg)) ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(flat, 1.0, cn / np.where(flat, -1.0, l1))
    return flat | (ratio >= cos2)


def window_for_uncertainty(
    config: SearchConfig,
    cam: CameraIntrinsics,
    T_world_cam: Pose,
    skeleton_points_ned_m: FloatArray,
    covariance_rot_trans: FloatArray | None,
) -> SearchConfig:
    """``config`` with its windows widened to ``window_sigmas`` of a pose uncertainty seen in the image.

    ``covariance_rot_trans``: 6x6 covariance of the pose searched from, GTSAM tangent order (rotation rad,
    translation m; e.g. :attr:`companion.core.graph.KeyframeEstimator.prediction_covariance`). Its largest
    rotation and translation sigmas move the skeleton by ``f * (sigma_rot + sigma_t / z)`` pixels, ``z`` the
    median depth of the skeleton points in front of the camera. The windows (point radius, line search half
    length) grow to that many sigmas, never below the configured ones nor above ``max_window_half_px``; a
    line search keeps its sample spacing. Unchanged without a covariance or ``window_sigmas``.
    """
    if config.window_sigmas is None or covariance_rot_trans is None:
        return config
    P = np.asarray(covariance_rot_trans, dtype=np.float64)
    if P.shape != (6, 6) or not np.all(np.isfinite(P)):
        return config
    pts_cam = T_world_cam.inverse().apply(np.asarray(skeleton_points_ned_m, dtype=np.float64))
    z = pts_cam[:, 2][pts_cam[:, 2] > config.min_depth_m]
    if len(z) == 0:
        return config
    sig_r = math.sqrt(max(float(np.linalg.eigvalsh(P[:3, :3]).max()), 0.0))
    sig_t = math.sqrt(max(float(np.linalg.eigvalsh(P[3:, 3:]).max()), 0.0))
    sigma_px = max(cam.fx_px, cam.fy_px) * (sig_r + sig_t / float(np.median(z)))
    half = min(config.window_sigmas * sigma_px, config.max_window_half_px)
    line_half = 0.5 * config.line_search_length_px
    if half <= max(config.point_radius_px, line_half):
        return config
    spacing = config.line_search_length_px / (config.line_samples - 1)
    length = max(config.line_search_length_px, 2.0 * half)
    samples = int(2 * math.ceil(0.5 * length / spacing) + 1)
    return dataclasses.replace(
        config,
        point_radius_px=max(config.point_radius_px, half),
        line_search_length_px=length,
        line_samples=min(samples, 1001),
    )
