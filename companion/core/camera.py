"""Pinhole camera with OpenCV distortion: projection, visibility and line clipping.

Points are projected from the world through ``T_cam_world`` (the inverse of the camera pose
``T_world_cam``) into pixel coordinates ``uv_px`` (u right, v down, origin at the top-left pixel's
corner as in OpenCV: the centre of pixel (0, 0) is at (0.0, 0.0)). Distortion maths is OpenCV's.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.core.frames import FloatArray, Pose
from companion.errors import ValidationError, require_finite

#: Points closer than this in front of the camera are treated as behind it (metres).
DEFAULT_NEAR_M = 0.2


def rescale_uv_px(uv_px: ArrayLike, from_size_px: tuple[int, int], to_size_px: tuple[int, int]) -> FloatArray:
    """Pixel coordinates (..., 2) in a ``from_size_px`` (width, height) image -> the same points in the image
    resized to ``to_size_px`` (pixel centres at integers, so ``(uv + 0.5) * scale - 0.5``)."""
    s = np.array([to_size_px[0] / from_size_px[0], to_size_px[1] / from_size_px[1]])
    return (np.asarray(uv_px, dtype=np.float64) + 0.5) * s - 0.5


@dataclass(frozen=True)
class CameraIntrinsics:
    """Image size in pixels, focal lengths and principal point in pixels, OpenCV distortion coefficients.

    ``dist`` is OpenCV's ``(k1, k2, p1, p2[, k3[, k4, k5, k6]])``; all zeros means a pure pinhole.
    """

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    dist: tuple[float, ...] = field(default=(0.0, 0.0, 0.0, 0.0, 0.0))

    def __post_init__(self) -> None:
        require_finite("camera intrinsics", [self.fx_px, self.fy_px, self.cx_px, self.cy_px])
        require_finite("camera distortion", self.dist)
        if self.width_px <= 0 or self.height_px <= 0:
            raise ValidationError(f"image size must be positive, got {self.width_px}x{self.height_px}")
        if self.fx_px <= 0 or self.fy_px <= 0:
            raise ValidationError(f"focal lengths must be positive, got fx={self.fx_px}, fy={self.fy_px}")
        if len(self.dist) not in (4, 5, 8, 12, 14):
            raise ValidationError(f"distortion must have 4, 5, 8, 12 or 14 coefficients, got {len(self.dist)}")
        object.__setattr__(self, "dist", tuple(float(d) for d in self.dist))

    @staticmethod
    def from_fov(width_px: int, height_px: int, hfov_deg: float) -> CameraIntrinsics:
        """Ideal pinhole with square pixels and the principal point at the image centre."""
        if not 1.0 < hfov_deg < 179.0:
            raise ValidationError(f"hfov_deg must be within (1, 179), got {hfov_deg}")
        f = (width_px / 2.0) / np.tan(np.radians(hfov_deg) / 2.0)
        return CameraIntrinsics(width_px, height_px, f, f, (width_px - 1) / 2.0, (height_px - 1) / 2.0)

    @property
    def K(self) -> FloatArray:
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    @property
    def dist_array(self) -> FloatArray:
        return np.asarray(self.dist, dtype=np.float64)

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist_array != 0.0))

    def scaled(self, width_px: int, height_px: int) -> CameraIntrinsics:
        """The same lens at another image resolution (focal lengths and principal point scaled)."""
        sx, sy = width_px / self.width_px, height_px / self.height_px
        cx, cy = rescale_uv_px((self.cx_px, self.cy_px), (self.width_px, self.height_px), (width_px, height_px))
        return CameraIntrinsics(width_px, height_px, self.fx_px * sx, self.fy_px * sy, float(cx), float(cy), self.dist)

    # ---- normalised <-> pixel ---------------------------------------------------------------------
    def max_normalized_radius(self) -> float:
        """Largest normalised radius (x/z, y/z) that maps inside a margin around the image.

        Beyond it, the distortion polynomial may fold back: those points are treated as invisible.
        """
        return _max_radius(self)

    def distort_normalized(self, xy: FloatArray) -> FloatArray:
        """Pixel coordinates (N, 2) of normalised image coordinates (N, 2) (x/z, y/z)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if not self.has_distortion:
            return np.stack([self.fx_px * xy[:, 0] + self.cx_px, self.fy_px * xy[:, 1] + self.cy_px], axis=1)
        pts = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        uv, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.K, self.dist_array)
        return uv.reshape(-1, 2)

    def undistort_pixels(self, uv_px: ArrayLike) -> FloatArray:
        """Normalised coordinates (N, 2) of pixels (N, 2) (OpenCV's iterative undistortion)."""
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 1, 2)
        return cv2.undistortPoints(uv, self.K, self.dist_array).reshape(-1, 2)

    def in_image(self, uv_px: ArrayLike, margin_px: float = 0.0) -> NDArray[np.bool_]:
        """Whether pixel coordinates fall inside the image (grown by ``margin_px``)."""
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
        return (
            (uv[:, 0] >= -0.5 - margin_px)
            & (uv[:, 0] <= self.width_px - 0.5 + margin_px)
            & (uv[:, 1] >= -0.5 - margin_px)
            & (uv[:, 1] <= self.height_px - 0.5 + margin_px)
        )


_RADIUS_CACHE: dict[CameraIntrinsics, float] = {}


def _max_radius(cam: CameraIntrinsics) -> float:
    if cam in _RADIUS_CACHE:
        return _RADIUS_CACHE[cam]
    corners = np.array(
        [
            [-0.5, -0.5],
            [cam.width_px - 0.5, -0.5],
            [-0.5, cam.height_px - 0.5],
            [cam.width_px - 0.5, cam.height_px - 0.5],
        ]
    )
    if cam.has_distortion:
        r_img = float(np.max(np.linalg.norm(cam.undistort_pixels(corners), axis=1)))
        # Walk out along the radius while distortion stays monotonic.
        rs = np.linspace(0.0, 4.0 * max(r_img, 0.5), 400)
        uv = cam.distort_normalized(np.stack([rs, np.zeros_like(rs)], axis=1))
        du = np.diff(uv[:, 0])
        bad = np.nonzero(du <= 0)[0]
        r_mono = rs[bad[0]] if len(bad) else rs[-1]
        r = min(r_mono, 2.0 * r_img)
    else:
        r = float(np.max(np.linalg.norm((corners - [cam.cx_px, cam.cy_px]) / [cam.fx_px, cam.fy_px], axis=1))) * 4.0
    _RADIUS_CACHE[cam] = r
    return r


@dataclass(frozen=True)
class Projection:
    """Result of projecting N points.

    ``uv_px`` (N, 2) pixel coordinates (NaN where ``in_front`` is False); ``depth_m`` (N,) camera z;
    ``in_front`` (N,) z beyond the near plane and within the lens's valid field; ``in_image`` (N,)
    in front and inside the image.
    """

    uv_px: FloatArray
    depth_m: FloatArray
    in_front: NDArray[np.bool_]
    in_image: NDArray[np.bool_]


def project_points(
    cam: CameraIntrinsics, T_cam_world: Pose, points_world: ArrayLike, near_m: float = DEFAULT_NEAR_M
) -> Projection:
    """Project world points (N, 3) through ``T_cam_world`` (world -> camera) into pixels."""
    pw = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    pc = T_cam_world.apply(pw)
    return project_camera_points(cam, pc, near_m)


def project_camera_points(cam: CameraIntrinsics, points_cam: ArrayLike, near_m: float = DEFAULT_NEAR_M) -> Projection:
    """Project camera-frame points (N, 3) into pixels."""
    pc = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    z = pc[:, 2]
    front = z > near_m
    xy = np.full((len(pc), 2), np.nan)
    safe_z = np.where(front, z, 1.0)
    xy_all = pc[:, :2] / safe_z[:, None]
    rmax = cam.max_normalized_radius()
    front &= np.linalg.norm(xy_all, axis=1) <= rmax
    uv = np.full((len(pc), 2), np.nan)
    if np.any(front):
        xy[front] = xy_all[front]
        uv[front] = cam.distort_normalized(xy[front])
    inside = front & cam.in_image(np.nan_to_num(uv, nan=-1e9))
    return Projection(uv, z, front, inside)


def clip_segment_near(
    a_cam: FloatArray, b_cam: FloatArray, near_m: float = DEFAULT_NEAR_M
) -> tuple[FloatArray, FloatArray] | None:
    """Clip a camera-frame 3D segment to ``z >= near_m``; None when entirely behind."""
    za, zb = float(a_cam[2]), float(b_cam[2])
    if za < near_m and zb < near_m:
        return None
    if za >= near_m and zb >= near_m:
        return a_cam, b_cam
    s = (near_m - za) / (zb - za)
    p = a_cam + s * (b_cam - a_cam)
    return (p, b_cam) if za < near_m else (a_cam, p)


def clip_segment_rect(
    p0: FloatArray, p1: FloatArray, xmin: float, ymin: float, xmax: float, ymax: float
) -> tuple[FloatArray, FloatArray] | None:
    """Liang-Barsky clip of a 2D segment to an axis-aligned rectangle; None when outside."""
    d = p1 - p0
    t0, t1 = 0.0, 1.0
    for p, q in (
        (-d[0], p0[0] - xmin),
        (d[0], xmax - p0[0]),
        (-d[1], p0[1] - ymin),
        (d[1], ymax - p0[1]),
    ):
        if p == 0.0:
            if q < 0.0:
                return None
            continue
        r = q / p
        if p < 0.0:
            if r > t1:
                return None
            t0 = max(t0, r)
        else:
            if r < t0:
                return None
            t1 = min(t1, r)
    return p0 + t0 * d, p0 + t1 * d


def project_segment(
    cam: CameraIntrinsics,
    T_cam_world: Pose,
    a_world: ArrayLike,
    b_world: ArrayLike,
    near_m: float = DEFAULT_NEAR_M,
    margin_px: float = 0.0,
    samples_if_distorted: int = 32,
) -> FloatArray | None:
    """Visible part of a world segment as an image polyline (K, 2) in pixels, or None if not visible.

    The segment is clipped to the near plane in 3D (so close partial views are correct), projected,
    and clipped to the image rectangle grown by ``margin_px``. With lens distortion, the segment is
    sampled and projected point by point (straight lines become curves).
    """
    a = T_cam_world.apply(np.asarray(a_world, dtype=np.float64))
    b = T_cam_world.apply(np.asarray(b_world, dtype=np.float64))
    clipped = clip_segment_near(a, b, near_m)
    if clipped is None:
        return None
    a, b = clipped
    xmin, ymin = -0.5 - margin_px, -0.5 - margin_px
    xmax, ymax = cam.width_px - 0.5 + margin_px, cam.height_px - 0.5 + margin_px
    if not cam.has_distortion:
        uv = cam.distort_normalized(np.stack([a[:2] / a[2], b[:2] / b[2]]))
        seg = clip_segment_rect(uv[0], uv[1], xmin, ymin, xmax, ymax)
        return None if seg is None else np.stack(seg)
    s = np.linspace(0.0, 1.0, samples_if_distorted)
    pts = a[None, :] + s[:, None] * (b - a)[None, :]
    proj = project_camera_points(cam, pts, near_m)
    ok = proj.in_front
    if not np.any(ok):
        return None
    uv = proj.uv_px
    pieces: list[FloatArray] = []
    for i in range(len(s) - 1):
        if ok[i] and ok[i + 1]:
            seg = clip_segment_rect(uv[i], uv[i + 1], xmin, ymin, xmax, ymax)
            if seg is not None:
                if not pieces or not np.allclose(pieces[-1], seg[0]):
                    pieces.append(seg[0])
                pieces.append(seg[1])
    if len(pieces) < 2:
        return None
    return np.stack(pieces)
