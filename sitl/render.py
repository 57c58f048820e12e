"""The synthetic camera: a photo-like image of wind turbines from any camera pose, by ray casting.

Each turbine is a handful of analytic primitives in world NED metres (:mod:`sitl.render_geometry`: the
classic cones, box and ellipsoid, or the detailed style of ``SceneAppearance.style``: reference-planform
twisted blades about their pitch axis, several nacelle shapes and spinners, tower flanges and door, leading-edge
erosion and soiling).

Rendering casts one ray per pixel through an undistorted pinhole (``x = (u - cx) / fx``,
``y = (v - cy) / fy``, ``z = 1``, so a hit's ray parameter is its camera depth), intersects every
primitive whose screen bounding box (near-plane clipped, so parts behind the camera are handled)
covers the pixel, keeps the nearest hit (a z-buffer), and shades it (hemispheric ambient + Lambert sun +
a little specular). The background is a sky gradient with procedural clouds on a cloud layer, the
sun, and the sea/land plane at the first turbine's base height (the horizon), all with distance haze.
Lens distortion, when the camera has any, is applied afterwards with ``cv2.remap``.

Outputs are at exactly the camera's resolution: the RGB image, a part mask (:class:`Part`), the depth
(camera z, metres, ``inf`` for sky) and a per-turbine instance mask.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, TypeAlias

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.core.camera import CameraIntrinsics
from companion.core.frames import FloatArray, Pose
from companion.core.skeleton import TurbineModel
from companion.errors import ValidationError
from sitl.appearance import (
    TILE_SIZE,
    SceneAppearance,
    SurfaceKind,
    apply_camera_effects,
    default_appearance,
    noise_tile,
)
from sitl.render_geometry import (
    Kind,
    Part,
    Primitive,
    blade_apparent_width_m,
    blade_chord_m,
    style_for,
    turbine_primitives,
)
from sitl.render_shadows import ground_shadow_mask, shadow_grid

__all__ = ["Part", "Primitive", "RenderResult", "blade_apparent_width_m", "blade_chord_m", "render",
           "turbine_primitives"]

log = logging.getLogger(__name__)

F32: TypeAlias = NDArray[np.float32]

#: Rays start this far in front of the camera (metres): surfaces closer than this are clipped.
RENDER_NEAR_M = 0.05
#: Largest enlargement of the pinhole canvas used to render a distorted lens.
_MAX_CANVAS_SCALE = 2.5
#: Largest pixel count of that canvas relative to the output image.
_MAX_CANVAS_PIXELS = 1.6


@dataclass(frozen=True)
class RenderResult:
    """One synthetic frame.

    ``image_rgb`` uint8 (H, W, 3); ``part_mask`` uint8 (H, W) of :class:`Part` values; ``depth_m``
    float32 (H, W) camera z of the visible surface (turbine or ground), ``inf`` for sky;
    ``instance_mask`` uint8 (H, W): 0 background, k + 1 where turbine ``k`` of the rendered list is seen.
    """

    image_rgb: NDArray[np.uint8]
    part_mask: NDArray[np.uint8]
    depth_m: F32
    instance_mask: NDArray[np.uint8]


# ---- camera ray grids -----------------------------------------------------------------------------
@dataclass(frozen=True)
class _Rays:
    """Per-pixel ray directions ``(X, Y, 1)`` of an undistorted pinhole, float32 (H, W) each."""

    X: F32
    Y: F32
    inv_norm: F32  # 1 / |(X, Y, 1)|


@lru_cache(maxsize=16)
def _rays(w: int, h: int, fx: float, fy: float, cx: float, cy: float) -> _Rays:
    xs = (np.arange(w, dtype=np.float64) - cx) / fx
    ys = (np.arange(h, dtype=np.float64) - cy) / fy
    X = np.ascontiguousarray(np.broadcast_to(xs[None, :], (h, w)), dtype=np.float32)
    Y = np.ascontiguousarray(np.broadcast_to(ys[:, None], (h, w)), dtype=np.float32)
    inv = (1.0 / np.sqrt(xs[None, :] ** 2 + ys[:, None] ** 2 + 1.0)).astype(np.float32)
    for arr in (X, Y, inv):
        arr.setflags(write=False)
    return _Rays(X, Y, inv)


def _lin(X: F32, Y: F32, a: float, b: float, c: float) -> F32:
    """``a X + b Y + c`` (float32)."""
    return cv2.addWeighted(X, float(a), Y, float(b), float(c))  # type: ignore[no-any-return]


def _wrap(u: F32, period: float) -> F32:
    """``u mod period`` (keeps texture look-ups in range: cv2's BORDER_WRAP is slow far outside)."""
    return u - np.floor(u * np.float32(1.0 / period)) * np.float32(period)


_EDGES = np.array([(i, i | (1 << b)) for i in range(8) for b in range(3) if not i & (1 << b)])


def _screen_boxes(
    corners_cam: FloatArray, fx: float, fy: float, cx: float, cy: float, w: int, h: int, near: float
) -> NDArray[np.int64]:
    """Pixel boxes (P, 4) ``u0, u1, v0, v1`` (half-open) of near-plane-clipped boxes (P, 8, 3); empty: u0 >= u1."""
    z = corners_cam[..., 2]
    front = z >= near
    a = corners_cam[:, _EDGES[:, 0]]
    b = corners_cam[:, _EDGES[:, 1]]
    za, zb = a[..., 2], b[..., 2]
    cross = (za - near) * (zb - near) < 0.0
    s = np.where(cross, (near - za) / np.where(cross, zb - za, 1.0), 0.0)
    pe = a + s[..., None] * (b - a)
    pts = np.concatenate([corners_cam, pe], axis=1)
    ok = np.concatenate([front, cross], axis=1)
    zz = np.where(ok, pts[..., 2], 1.0)
    u = fx * pts[..., 0] / zz + cx
    v = fy * pts[..., 1] / zz + cy
    big = 1e9
    umin = np.where(ok, u, big).min(axis=1)
    umax = np.where(ok, u, -big).max(axis=1)
    vmin = np.where(ok, v, big).min(axis=1)
    vmax = np.where(ok, v, -big).max(axis=1)
    out = np.empty((len(corners_cam), 4), dtype=np.int64)
    out[:, 0] = np.clip(np.floor(umin), 0, w)
    out[:, 1] = np.clip(np.ceil(umax) + 1, 0, w)
    out[:, 2] = np.clip(np.floor(vmin), 0, h)
    out[:, 3] = np.clip(np.ceil(vmax) + 1, 0, h)
    out[~ok.any(axis=1)] = 0
    return out


# ---- the renderer -------------------------------------------------------------------------------------
@dataclass
class _Buffers:
    """Z-buffer and G-buffer of the turbine pass (H, W) each."""

    depth: F32
    inten: F32
    albedo: tuple[F32, F32, F32]
    part: NDArray[np.uint8]
    inst: NDArray[np.uint8]
    direct: F32 | None = None  # the sun's direct share of ``inten`` (for cast shadows), when kept


def render(
    turbines: TurbineModel | Sequence[TurbineModel],
    cam: CameraIntrinsics,
    T_world_cam: Pose,
    appearance: SceneAppearance | None = None,
    *,
    camera_effects: bool = True,
    jpeg: bool = True,
) -> RenderResult:
    """Render turbines seen by a camera at ``T_world_cam`` (camera optical frame -> world NED).

    Args:
        turbines: one turbine or several (a wind farm); the ground plane is at the first one's base.
        cam: intrinsics; the output has exactly ``cam.width_px`` x ``cam.height_px`` pixels and the
            lens distortion of ``cam.dist``.
        T_world_cam: camera pose.
        appearance: scene look; default :func:`sitl.appearance.default_appearance`.
        camera_effects: apply exposure, blur, noise (and JPEG if ``jpeg``) from the appearance.
        jpeg: include the appearance's JPEG round trip (switch off when the caller saves a JPEG itself).
    Returns:
        :class:`RenderResult`.
    """
    models = [turbines] if isinstance(turbines, TurbineModel) else list(turbines)
    if not models:
        raise ValidationError("render needs at least one turbine")
    if len(models) > 254:
        raise ValidationError(f"render takes at most 254 turbines, got {len(models)}")
    app = appearance if appearance is not None else default_appearance()
    if cam.has_distortion:
        img, part, depth, inst = _render_distorted(models, cam, T_world_cam, app)
    else:
        img, part, depth, inst = _render_pinhole(
            models, cam.width_px, cam.height_px, cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px, T_world_cam, app
        )
    if camera_effects:
        out = apply_camera_effects(img, app, jpeg=jpeg)
    else:
        out = cv2.convertScaleAbs(cv2.max(img, (0.0, 0.0, 0.0, 0.0)), alpha=255.0)
    return RenderResult(out, part, depth, inst)


def _interp_grid(g: FloatArray, w: int, h: int) -> FloatArray:
    """Bilinear interpolation of a grid (nv, nu) spanning pixels 0..w-1, 0..h-1 (corners aligned) to (h, w)."""
    nv, nu = g.shape

    def axis(n_out: int, n_grid: int) -> tuple[NDArray[np.int64], FloatArray]:
        f = np.arange(n_out) * (n_grid - 1) / max(n_out - 1, 1)
        i0 = np.minimum(np.floor(f).astype(np.int64), n_grid - 2)
        return i0, f - i0

    iu, wu = axis(w, nu)
    iv, wv = axis(h, nv)
    rows = g[:, iu] * (1.0 - wu) + g[:, iu + 1] * wu  # (nv, w)
    return rows[iv] * (1.0 - wv)[:, None] + rows[iv + 1] * wv[:, None]


@lru_cache(maxsize=32)
def _distortion_maps(cam: CameraIntrinsics) -> tuple[tuple[int, int, float, float, float, float], F32, F32]:
    """A pinhole canvas (w, h, fx, fy, cx, cy) covering every output pixel's ray, and remap maps into it.

    The undistorted ray of each output pixel is computed on a coarse grid (every ~8 px) and
    interpolated (the lens model is smooth). The canvas keeps the camera's focal length unless that
    would need more than ``_MAX_CANVAS_PIXELS`` times the output's pixels (strong barrel distortion):
    then its focal length shrinks to fit.
    """
    W, H = cam.width_px, cam.height_px
    nu, nv = max(2, W // 8 + 1), max(2, H // 8 + 1)
    gu, gv = np.linspace(0.0, W - 1.0, nu), np.linspace(0.0, H - 1.0, nv)
    uu, vv = np.meshgrid(gu, gv)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10)
    pts = np.stack([uu.ravel(), vv.ravel()], axis=1).reshape(-1, 1, 2)
    g = cv2.undistortPoints(pts, cam.K, cam.dist_array, None, None, None, crit).reshape(nv, nu, 2)
    xn = _interp_grid(g[..., 0], W, H)
    yn = _interp_grid(g[..., 1], W, H)
    # Limit the field (a wild lens model must not blow up the canvas); the maps clamp into it.
    x_lo = max(float(xn.min()), (-0.5 - cam.cx_px) / cam.fx_px * _MAX_CANVAS_SCALE)
    x_hi = min(float(xn.max()), (W - 0.5 - cam.cx_px) / cam.fx_px * _MAX_CANVAS_SCALE)
    y_lo = max(float(yn.min()), (-0.5 - cam.cy_px) / cam.fy_px * _MAX_CANVAS_SCALE)
    y_hi = min(float(yn.max()), (H - 0.5 - cam.cy_px) / cam.fy_px * _MAX_CANVAS_SCALE)
    need = (x_hi - x_lo) * cam.fx_px * (y_hi - y_lo) * cam.fy_px
    s = min(1.0, float(np.sqrt(_MAX_CANVAS_PIXELS * W * H / max(need, 1.0))))
    fx, fy = cam.fx_px * s, cam.fy_px * s
    cx, cy = -x_lo * fx + 1.0, -y_lo * fy + 1.0
    cw = int(np.ceil((x_hi - x_lo) * fx)) + 3
    ch = int(np.ceil((y_hi - y_lo) * fy)) + 3
    mx = (xn * fx + cx).astype(np.float32)
    my = (yn * fy + cy).astype(np.float32)
    return (cw, ch, fx, fy, cx, cy), mx, my


def _render_distorted(
    models: list[TurbineModel], cam: CameraIntrinsics, T_world_cam: Pose, app: SceneAppearance
) -> tuple[F32, NDArray[np.uint8], F32, NDArray[np.uint8]]:
    (cw, ch, fx, fy, cx, cy), mx, my = _distortion_maps(cam)
    img, part, depth, inst = _render_pinhole(models, cw, ch, fx, fy, cx, cy, T_world_cam, app)
    img = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    part = cv2.remap(part, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
    inst = cv2.remap(inst, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
    depth = cv2.remap(depth, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
    return img, part, depth, inst


def _make_rays(w: int, h: int, fx: float, fy: float, cx: float, cy: float) -> _Rays:
    return _rays.__wrapped__(w, h, fx, fy, cx, cy)


def _render_pinhole(
    models: list[TurbineModel],
    w: int,
    h: int,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    T_world_cam: Pose,
    app: SceneAppearance,
) -> tuple[F32, NDArray[np.uint8], F32, NDArray[np.uint8]]:
    """Background at full resolution, then one turbine pass per turbine (far to near) on its screen box.

    Small on screen (far views), a turbine pass takes 3x3 or 2x2 samples per pixel: thin blades and
    edges get partial coverage instead of breaking up. ``part_mask``/``instance_mask``/``depth_m``
    report the nearest turbine sample of a pixel (any coverage counts).
    """
    rays = _rays(w, h, float(fx), float(fy), float(cx), float(cy))
    R = T_world_cam.R
    c = T_world_cam.t
    ground_z = float(models[0].base_ned_m[2])
    chans, depth = _background(rays, R, c, ground_z, float(fx), app)
    part = np.zeros((h, w), dtype=np.uint8)
    inst = np.zeros((h, w), dtype=np.uint8)
    if app.style is not None and app.style.shadows and app.sun_elevation_deg > 0.0 and app.sun_strength > 0.05:
        _ground_shadows(models, app, R, c, (fx, fy, cx, cy), depth, chans)
    order = sorted(range(len(models)), key=lambda k: -float(np.linalg.norm(models[k].skeleton().points_ned_m[2] - c)))
    for k in order:
        m = models[k]
        pal = app.material_palette(m.appearance.paint_rgb)
        prims = turbine_primitives(m, app.blade_pitch_deg, app.tip_bands, app.base_band, style_for(m, k, c, app))
        corners = np.stack([p.corners_ned_m for p in prims])  # (P, 8, 3)
        corners_cam = (corners - c) @ R  # world -> camera: R^T (p - c)
        boxes = _screen_boxes(corners_cam, fx, fy, cx, cy, w, h, RENDER_NEAR_M)
        live = (boxes[:, 0] < boxes[:, 1]) & (boxes[:, 2] < boxes[:, 3])
        if live.any():
            region = (int(boxes[live, 0].min()), int(boxes[live, 1].max()), int(boxes[live, 2].min()),
                      int(boxes[live, 3].max()))
            _turbine_pass(k + 1, prims, pal, corners_cam, region, R, c, fx, fy, cx, cy, w, h, app,
                          chans, part, depth, inst)
    return cv2.merge(chans), part, depth, inst


def _turbine_pass(
    instance: int,
    prims: tuple[Primitive, ...],
    pal: NDArray[np.float32],
    corners_cam: FloatArray,
    region: tuple[int, int, int, int],
    R: FloatArray,
    c: FloatArray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    w: int,
    h: int,
    app: SceneAppearance,
    chans: list[F32],
    part: NDArray[np.uint8],
    depth: F32,
    inst: NDArray[np.uint8],
) -> None:
    """Render one turbine's primitives over its screen region and composite them into the frame."""
    u0, u1, v0, v1 = region
    rw, rh = u1 - u0, v1 - v0
    frac = rw * rh / float(w * h)
    ss = 3 if frac < 0.08 else 2 if frac < 0.3 else 1
    sl = (slice(v0, v1), slice(u0, u1))
    # The region as a virtual pinhole camera with ss x ss samples per pixel.
    sw, sh = rw * ss, rh * ss
    scx, scy = (cx - u0 + 0.5) * ss - 0.5, (cy - v0 + 0.5) * ss - 0.5
    sub_rays = _make_rays(sw, sh, fx * ss, fy * ss, scx, scy)
    prev_depth = depth[sl]
    sub_depth = np.repeat(np.repeat(prev_depth, ss, axis=0), ss, axis=1) if ss > 1 else prev_depth.copy()
    buf = _Buffers(
        depth=sub_depth,
        inten=np.zeros((sh, sw), dtype=np.float32),
        albedo=(np.zeros((sh, sw), np.float32), np.zeros((sh, sw), np.float32), np.zeros((sh, sw), np.float32)),
        part=np.zeros((sh, sw), dtype=np.uint8),
        inst=np.zeros((sh, sw), dtype=np.uint8),
    )
    shadows = app.style is not None and app.style.shadows and app.sun_elevation_deg > 0.0 and app.sun_strength > 0.05
    if shadows:
        buf.direct = np.zeros((sh, sw), np.float32)
    _draw_primitives([(instance, p, pal) for p in prims], corners_cam, sub_rays, R, c, fx * ss, fy * ss, scx, scy,
                     sw, sh, app, buf)
    hit = buf.part > 0
    if not hit.any():
        return
    if shadows:
        _cast_shadows(prims, buf, sub_rays, R, c, app)
    hitf = hit.astype(np.float32)
    keep = cv2.exp(buf.depth * np.float32(-1.0 / app.visibility_m))  # 1 - haze
    keep *= hitf
    alpha = cv2.resize(hitf, (rw, rh), interpolation=cv2.INTER_AREA) if ss > 1 else hitf
    for ch, alb, hz in zip(chans, buf.albedo, app.haze_rgb, strict=True):
        col = alb * buf.inten  # turbine colour with haze, times coverage: (col - hz) keep + hz hit
        col -= np.float32(hz)
        col *= keep
        col += hitf * np.float32(hz)
        reg = ch[sl]
        if ss > 1:
            reg *= np.float32(1.0) - alpha
            reg += cv2.resize(col, (rw, rh), interpolation=cv2.INTER_AREA)
        else:
            np.copyto(reg, col, where=hit)
    if ss == 1:
        np.copyto(part[sl], buf.part, where=hit)
        np.copyto(inst[sl], buf.inst, where=hit)
        np.copyto(depth[sl], buf.depth, where=hit)
        return

    # Nearest sample of each pixel's ss x ss block, where any sample hit this turbine.
    def blocks(a: NDArray[Any]) -> NDArray[Any]:
        return a.reshape(rh, ss, rw, ss).transpose(0, 2, 1, 3).reshape(rh, rw, ss * ss)

    d = blocks(buf.depth)
    k = np.argmin(d, axis=2)[..., None]
    covered = np.take_along_axis(blocks(hit), k, axis=2)[..., 0]  # the nearest sample is this turbine's
    np.copyto(depth[sl], np.take_along_axis(d, k, axis=2)[..., 0], where=covered)
    np.copyto(part[sl], np.take_along_axis(blocks(buf.part), k, axis=2)[..., 0], where=covered)
    np.copyto(inst[sl], np.take_along_axis(blocks(buf.inst), k, axis=2)[..., 0], where=covered)


def _ground_shadows(models: list[TurbineModel], app: SceneAppearance, R: FloatArray, c: FloatArray,
                    pinhole: tuple[float, float, float, float], depth: F32, chans: list[F32]) -> None:
    """The turbines' shadows on the ground (:func:`sitl.render_shadows.ground_shadow_mask`): the ground's sunlit
    share of the light taken off under them."""
    h, w = depth.shape
    sun_dir = app.sun_dir_ned
    sun = app.sun_strength * max(float(-sun_dir[2]), 0.0)
    share = np.float32(sun / (app.ambient * 0.8 + sun))
    prims = tuple(
        p
        for k, m in enumerate(models)
        for p in turbine_primitives(m, app.blade_pitch_deg, app.tip_bands, app.base_band, style_for(m, k, c, app))
    )
    cov = ground_shadow_mask(prims, float(models[0].base_ned_m[2]), sun_dir, R, c, pinhole, w, h, RENDER_NEAR_M)
    if cov is None:
        return
    cov[~np.isfinite(depth)] = 0.0  # the sky takes no shadow
    keep = np.float32(1.0) - cov * share
    for ch in chans:
        ch *= keep


def _cast_shadows(prims: tuple[Primitive, ...], buf: _Buffers, rays: _Rays, R: FloatArray, c: FloatArray,
                  app: SceneAppearance) -> None:
    """Take the sun's direct light off the pass's surface points that the turbine's own solids shade."""
    assert buf.direct is not None
    shade = shadow_grid(buf.depth, buf.part > 0, rays.X, rays.Y, R, c, prims, app.sun_dir_ned)
    if shade is not None:
        buf.inten -= buf.direct * shade


def _horizon_relief(sky: list[F32], x: F32, y: F32, R: FloatArray, e: F32, fx: float, app: SceneAppearance) -> None:
    """Distant hills over the horizon: up to ``horizon_relief_deg`` high, hazy ground colour (depth stays sky)."""
    wx = _lin(x, y, R[0, 0], R[0, 1], R[0, 2])
    wy = _lin(x, y, R[1, 0], R[1, 1], R[1, 2])
    az = cv2.phase(wx, wy)  # 0 .. 2 pi, world azimuth of the ray
    row = noise_tile(app.ground_tile)[37:38]  # one periodic row of 1/f noise: a skyline profile
    u = _wrap(az * np.float32(3.0 * TILE_SIZE / (2.0 * np.pi)), TILE_SIZE)
    prof = cv2.remap(row, u, np.zeros_like(u), cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    rel = np.sin(np.radians(app.horizon_relief_deg) * (np.float32(0.2) + np.float32(0.8) * prof))
    m = np.clip((rel - e) * np.float32(0.8 * fx), 0.0, 1.0)  # a soft edge of about a pixel
    sun_up = max(float(-app.sun_dir_ned[2]), 0.0)
    light = (app.ambient * 0.8 + app.sun_strength * sun_up) / (0.45 * 0.8 + 0.75 * np.sin(np.radians(40.0)))
    keep = 1.0 - app.horizon_haze
    for s, ga, gb, hz in zip(sky, app.ground_rgb_a, app.ground_rgb_b, app.haze_rgb, strict=True):
        terr = hz + (0.5 * (ga + gb) * light - hz) * keep
        s += (np.float32(terr) - s) * m


def _background(
    rays: _Rays, R: FloatArray, c: FloatArray, ground_z: float, fx: float, app: SceneAppearance
) -> tuple[list[F32], F32]:
    """Sky (gradient, sun, clouds) and ground/sea with haze: 3 colour planes (H, W) and depth (H, W)."""
    X, Y, IV = rays.X, rays.Y, rays.inv_norm
    h, w = X.shape
    chans = [np.empty((h, w), dtype=np.float32) for _ in range(3)]
    depth = np.full((h, w), np.inf, dtype=np.float32)
    height = ground_z - float(c[2])  # camera height above the ground plane (NED z is down)
    sun_w = app.sun_dir_ned
    sun_c = R.T @ sun_w  # towards the sun, camera frame

    # The world z of a ray direction is linear in (X, Y): rows holding any sky / any ground.
    wz_a = R[2, 0] * X[:, 0] + R[2, 1] * Y[:, 0] + R[2, 2]
    wz_b = R[2, 0] * X[:, -1] + R[2, 1] * Y[:, 0] + R[2, 2]
    eps = 1e-5
    above = height > 0.0
    has_ground = (np.maximum(wz_a, wz_b) > eps) & above
    has_sky = ~((np.minimum(wz_a, wz_b) > eps) & above)
    sky_rows = np.nonzero(has_sky)[0]
    ground_rows = np.nonzero(has_ground)[0]

    if len(sky_rows):
        sl = slice(int(sky_rows[0]), int(sky_rows[-1]) + 1)
        x, y, iv = X[sl], Y[sl], IV[sl]
        wz = _lin(x, y, R[2, 0], R[2, 1], R[2, 2])
        e = cv2.max(cv2.multiply(wz, iv, scale=-1.0), 0.0)  # sine of the elevation, >= 0
        f = cv2.sqrt(e)
        cs = cv2.multiply(_lin(x, y, sun_c[0], sun_c[1], sun_c[2]), iv)  # cosine of the angle to the sun
        cs -= np.float32(1.0)
        glow = cv2.addWeighted(
            cv2.exp(cs * np.float32(900.0)), 1.5, cv2.exp(cs * np.float32(6.0)), 0.25 * app.sun_strength, 0.0
        )
        sky = []
        for zen, hor in zip(app.sky_zenith_rgb, app.sky_horizon_rgb, strict=True):
            s = cv2.addWeighted(f, zen - hor, glow, 1.0, hor)
            sky.append(s)
        if app.cloud_cover > 0.01:
            kc = app.cloud_height_m / app.cloud_period_m * TILE_SIZE  # texels per unit of ray slope
            sc = np.float32(kc) / cv2.max(cv2.multiply(wz, wz, scale=0.0) - wz, 1e-3)
            wx = _lin(x, y, R[0, 0], R[0, 1], R[0, 2])
            wy = _lin(x, y, R[1, 0], R[1, 1], R[1, 2])
            ox = c[0] / app.cloud_period_m * TILE_SIZE + app.cloud_offset[0] * TILE_SIZE
            oy = c[1] / app.cloud_period_m * TILE_SIZE + app.cloud_offset[1] * TILE_SIZE
            mu = _wrap(cv2.multiply(wx, sc) + np.float32(ox % TILE_SIZE), TILE_SIZE)
            mv = _wrap(cv2.multiply(wy, sc) + np.float32(oy % TILE_SIZE), TILE_SIZE)
            tex = cv2.remap(noise_tile(app.cloud_tile), mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
            # Crude mip-mapping: texture contrast fades where a pixel spans several texels (far, grazing).
            # Footprint (texels per pixel, geometric mean of radial and tangential) = kc / (fx e^1.5).
            e15 = cv2.max(cv2.multiply(e, cv2.sqrt(e)), 1e-6)
            fade = cv2.exp(cv2.divide(np.float32(-0.25 * kc / fx), e15))
            tex -= np.float32(0.5)
            tex *= fade
            thr = np.float32(0.5 - app.cloud_cover)
            dens = np.clip((tex - thr) * np.float32(4.0), 0.0, 1.0)
            dens *= np.float32(1.0) - cv2.exp(e * np.float32(-14.0))
            thick = np.clip((tex - thr) * np.float32(1.5), 0.0, 1.0)
            thick *= np.float32(-app.cloud_shadow)
            thick += np.float32(1.0)
            for s, crgb in zip(sky, app.cloud_rgb, strict=True):
                cl = thick * np.float32(crgb)
                cl -= s
                cl *= dens
                s += cl
        if app.horizon_relief_deg > 0.0:
            _horizon_relief(sky, x, y, R, e, fx, app)
        for ch, s in zip(chans, sky, strict=True):
            ch[sl] = s

    if len(ground_rows):
        sl = slice(int(ground_rows[0]), int(ground_rows[-1]) + 1)
        x, y, iv = X[sl], Y[sl], IV[sl]
        wx = _lin(x, y, R[0, 0], R[0, 1], R[0, 2])
        wy = _lin(x, y, R[1, 0], R[1, 1], R[1, 2])
        wz = _lin(x, y, R[2, 0], R[2, 1], R[2, 2])
        is_g = wz > eps
        wzc = cv2.max(wz, eps)
        t = np.float32(height) / wzc  # camera depth of the ground hit
        tf = cv2.min(t, 1e5)
        kk = TILE_SIZE / app.ground_period_m
        ang = np.radians(app.ground_angle_deg)
        ca, sa = np.cos(ang) * kk, np.sin(ang) * kk
        st = app.ground_stretch
        gx = cv2.multiply(wx, tf)
        gx += np.float32(c[0])
        gy = cv2.multiply(wy, tf)
        gy += np.float32(c[1])
        ox, oy = app.ground_offset[0] * TILE_SIZE, app.ground_offset[1] * TILE_SIZE
        mu = cv2.addWeighted(gx, ca, gy, sa, ox)
        mv = cv2.addWeighted(gy, ca * st, gx, -sa * st, oy)
        tile = noise_tile(app.ground_tile)
        tex = cv2.remap(tile, _wrap(mu, TILE_SIZE), _wrap(mv, TILE_SIZE), cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        det = cv2.remap(
            tile, _wrap(mu * np.float32(9.1) + np.float32(oy), TILE_SIZE),
            _wrap(mv * np.float32(9.1) + np.float32(ox), TILE_SIZE), cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP,
        )
        # Crude mip-mapping: a pixel spans height / (fx sin^1.5 grazing) metres (geometric mean of the
        # radial and tangential footprints); texture contrast fades beyond a few texels per pixel.
        sg = cv2.multiply(wzc, iv)
        sg15 = cv2.max(cv2.multiply(sg, cv2.sqrt(sg)), 1e-8)
        fp = height * kk * max(1.0, st) / fx  # texels per pixel looking straight down
        fade = cv2.exp(cv2.divide(np.float32(-0.25 * fp), sg15))
        fade_d = cv2.exp(cv2.divide(np.float32(-0.25 * fp * 9.1), sg15))
        sun_up = max(float(-sun_w[2]), 0.0)
        light = (app.ambient * 0.8 + app.sun_strength * sun_up) / (0.45 * 0.8 + 0.75 * np.sin(np.radians(40.0)))
        tex -= np.float32(0.5)
        tex *= fade
        if app.surface is SurfaceKind.LAND:  # sharper patches: fields, woods, bare earth
            mix = np.clip(cv2.addWeighted(tex, app.ground_contrast * 2.5, tex, 0.0, 0.5), 0.0, 1.0)
        else:
            mix = cv2.addWeighted(tex, app.ground_contrast, tex, 0.0, 0.5)
        det -= np.float32(0.5)
        det *= fade_d
        br = cv2.addWeighted(det, 0.35 * light, det, 0.0, light)
        haze_keep = cv2.exp(tf * np.float32(-1.0 / app.visibility_m))
        if app.surface is SurfaceKind.SEA and app.glint > 0:
            q = R.T @ (sun_w * np.array([1.0, 1.0, -1.0]))  # the sun mirrored in the sea, camera frame
            cg = cv2.multiply(_lin(x, y, q[0], q[1], q[2]), iv)
            cg -= np.float32(1.0)
            gl = cv2.exp(cg * np.float32(40.0))
            gl *= tex + np.float32(0.8)
            gl *= np.float32(app.glint)
        else:
            gl = None
        for ch, a, b, hz in zip(chans, app.ground_rgb_a, app.ground_rgb_b, app.haze_rgb, strict=True):
            col = cv2.addWeighted(mix, b - a, mix, 0.0, a)
            col *= br
            if gl is not None:
                col += gl
            col -= np.float32(hz)
            col *= haze_keep
            col += np.float32(hz)
            np.copyto(ch[sl], col, where=is_g)
        np.copyto(depth[sl], t, where=is_g)
    return chans, depth


def _draw_primitives(
    prims: list[tuple[int, Primitive, NDArray[np.float32]]],
    corners_cam: FloatArray,
    rays: _Rays,
    R: FloatArray,
    c: FloatArray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    w: int,
    h: int,
    app: SceneAppearance,
    buf: _Buffers,
) -> None:
    """Intersect, z-test and shade every primitive inside its screen box; writes ``buf``."""
    boxes = _screen_boxes(corners_cam, fx, fy, cx, cy, w, h, RENDER_NEAR_M)
    sun_w = app.sun_dir_ned
    up_w = np.array([0.0, 0.0, -1.0])
    sun_c = R.T @ sun_w
    amb, sun_s, spec_s = 0.62 * app.ambient, app.sun_strength, np.float32(app.specular)
    for (inst, p, pal), (u0, u1, v0, v1) in zip(prims, boxes, strict=True):
        if u0 >= u1 or v0 >= v1:
            continue
        M = p.scale[:, None] * (p.axes @ R)  # camera -> local (scaled)
        O = p.scale * (p.axes @ (c - p.origin_ned_m))  # camera centre in local coordinates
        sl = (slice(v0, v1), slice(u0, u1))
        x, y = rays.X[sl], rays.Y[sl]
        Dx = _lin(x, y, M[0, 0], M[0, 1], M[0, 2])
        Dy = _lin(x, y, M[1, 0], M[1, 1], M[1, 2])
        Dz = _lin(x, y, M[2, 0], M[2, 1], M[2, 2])
        zl: F32 | None = None
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            if p.kind is Kind.CONE:
                t, gx, gy, gz, zl = _hit_cone(Dx, Dy, Dz, O, p.r0, p.k, p.length)
            elif p.kind is Kind.ELLIPSOID:
                t, gx, gy, gz = _hit_ellipsoid(Dx, Dy, Dz, O)
            else:
                t, gx, gy, gz = _hit_box(Dx, Dy, Dz, O)
            dep = buf.depth[sl]
            win = t < dep
            if not win.any():
                continue
            # n = M^T g / |M^T g|; with M = S Q (Q orthonormal): n.L = g.(S Q L) / |S g|, n.V = -g.D / (|S g| |d|).
            S = p.scale
            Lv = S * (p.axes @ sun_w)
            Uv = S * (p.axes @ up_w)
            sgx = gx * np.float32(S[0]) if S[0] != 1.0 else gx
            sgy = gy * np.float32(S[1]) if S[1] != 1.0 else gy
            sgz = gz * np.float32(S[2]) if S[2] != 1.0 else gz
            n2 = cv2.multiply(sgx, sgx)
            n2 += cv2.multiply(sgy, sgy)
            n2 += cv2.multiply(sgz, sgz)
            inv_n = 1.0 / cv2.sqrt(n2)
            nL = cv2.addWeighted(gx, Lv[0], gy, Lv[1], 0.0)
            nL += gz * np.float32(Lv[2])
            nL *= inv_n
            nU = cv2.addWeighted(gx, Uv[0], gy, Uv[1], 0.0)
            nU += gz * np.float32(Uv[2])
            nU *= inv_n
            ivd = rays.inv_norm[sl]
            nV = cv2.multiply(gx, Dx)
            nV += cv2.multiply(gy, Dy)
            nV += cv2.multiply(gz, Dz)
            nV *= inv_n
            nV *= ivd
            np.negative(nV, out=nV)
            flip = nV < 0.0  # hit from inside (through an open end): light the inner face
            if p.outer_only and flip.any():  # ... or, for overlapping segments, see through to the next one
                win &= ~flip
                flip[:] = False
            if flip.any():
                np.negative(nL, out=nL, where=flip)
                np.negative(nU, out=nU, where=flip)
                np.negative(nV, out=nV, where=flip)
            LdV = cv2.multiply(_lin(x, y, sun_c[0], sun_c[1], sun_c[2]), ivd, scale=-1.0)
            nH = cv2.divide(nL + nV, cv2.sqrt(cv2.max(LdV * np.float32(2.0) + np.float32(2.0), 1e-6)))
            nH = cv2.max(nH, 0.0)
            nH *= nH
            nH *= nH
            nH *= nH
            nH *= nH
            inten = cv2.addWeighted(nU, 0.38 / 0.62 * amb, cv2.max(nL, 0.0), sun_s, amb)
            inten += nH * spec_s
            if buf.direct is not None:
                direct = cv2.addWeighted(cv2.max(nL, 0.0), sun_s, nH, float(spec_s), 0.0)
                np.copyto(buf.direct[sl], direct, where=win)
        np.copyto(dep, t, where=win)
        np.copyto(buf.inten[sl], inten, where=win)
        np.copyto(buf.part[sl], np.uint8(p.part), where=win)
        np.copyto(buf.inst[sl], np.uint8(inst), where=win)
        col = pal[p.material]
        for ch, v in zip(buf.albedo, col, strict=True):
            np.copyto(ch[sl], v, where=win)
        if zl is not None and p.bands:
            zg = zl + np.float32(p.z_offset)
            for lo, hi, m in p.bands:
                if lo > p.z_offset + p.length or hi < p.z_offset:
                    continue
                band = win & (zg >= lo) & (zg <= hi)
                for ch, v in zip(buf.albedo, pal[m], strict=True):
                    np.copyto(ch[sl], v, where=band)
        if zl is not None and app.style is not None and (
            (p.soil and app.style.soiling >= 0.05) or p.erosion_from_m < p.z_offset + p.length
        ):
            with np.errstate(invalid="ignore"):  # NaN where the rays missed: masked by ``win``
                _weather(p, app, zl, gx, gy, win, buf, sl)


def _weather(
    p: Primitive, app: SceneAppearance, zl: F32, gx: F32, gy: F32, win: NDArray[np.bool_], buf: _Buffers,
    sl: tuple[slice, slice],
) -> None:
    """Soiling (streaks along the cone's axis) and leading-edge erosion (local x < 0) on a cone's albedo."""
    assert app.style is not None
    zg = zl + np.float32(p.z_offset)
    ang = cv2.phase(gx, gy)  # angle round the (scaled, circular) section, 0..2 pi
    tile = noise_tile((app.cloud_tile + 3) % 8)
    mu = _wrap(ang * np.float32(TILE_SIZE / (2.0 * np.pi)), TILE_SIZE)
    mv = _wrap(zg * np.float32(TILE_SIZE / 40.0), TILE_SIZE)
    tex = cv2.remap(tile, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    f = np.ones_like(zg)
    if p.soil and app.style.soiling >= 0.05:
        f -= np.float32(0.35 * app.style.soiling) * cv2.max(tex - np.float32(0.35), 0.0)
    if p.erosion_from_m < p.z_offset + p.length:
        r = zl * np.float32(p.k) + np.float32(p.r0)
        le = cv2.max(-gx / cv2.max(r, 1e-3) - np.float32(0.55), 0.0) * np.float32(1.0 / 0.45)  # 0 .. 1 at the edge
        out = np.clip((zg - np.float32(p.erosion_from_m)) * np.float32(0.2), 0.0, 1.0)  # over 5 m
        f -= le * out * (np.float32(0.25) + np.float32(0.45) * tex) * np.float32(app.style.erosion)
    for ch in buf.albedo:
        reg = ch[sl]
        np.copyto(reg, reg * f, where=win)


def _hit_cone(
    Dx: F32, Dy: F32, Dz: F32, O: FloatArray, r0: float, k: float, length: float
) -> tuple[F32, F32, F32, F32, F32]:
    """Nearest hit of rays ``O + t D`` (local) with ``x^2 + y^2 = (r0 + k z)^2``, ``0 <= z <= length``.

    Both roots are tried (rays through an open end, or crossing the other nappe of the double cone).
    Returns ``t`` (inf where missed), the local gradient ``(gx, gy, gz)`` and the hit's local ``z``.
    """
    Ox, Oy, Oz = (float(v) for v in O)
    q = r0 + k * Oz
    A = cv2.multiply(Dx, Dx)
    A += cv2.multiply(Dy, Dy)
    if k != 0.0:
        A -= cv2.multiply(Dz, Dz, scale=k * k)
    Bh = cv2.addWeighted(Dx, Ox, Dy, Oy, 0.0)  # B / 2
    if k != 0.0:
        Bh -= Dz * np.float32(k * q)
    C = Ox * Ox + Oy * Oy - q * q
    disc = cv2.multiply(Bh, Bh)
    disc -= A * np.float32(C)
    sq = np.sqrt(disc)  # NaN where the ray misses: every comparison below is then False
    inv_a = 1.0 / A
    t1 = cv2.multiply(-Bh - sq, inv_a)
    t2 = cv2.multiply(sq - Bh, inv_a)
    tlo = np.minimum(t1, t2)
    thi = np.maximum(t1, t2)
    zlo = Dz * tlo
    zlo += np.float32(Oz)
    zhi = Dz * thi
    zhi += np.float32(Oz)
    vlo = (tlo > RENDER_NEAR_M) & (zlo >= 0.0) & (zlo <= length)
    vhi = (thi > RENDER_NEAR_M) & (zhi >= 0.0) & (zhi <= length)
    t = np.full(A.shape, np.inf, dtype=np.float32)
    np.copyto(t, thi, where=vhi)
    np.copyto(t, tlo, where=vlo)
    np.copyto(zhi, zlo, where=vlo)
    gx = Dx * t
    gx += np.float32(Ox)
    gy = Dy * t
    gy += np.float32(Oy)
    gz = zhi * np.float32(-k * k)
    gz += np.float32(-k * r0)
    return t, gx, gy, gz, zhi


def _hit_ellipsoid(Dx: F32, Dy: F32, Dz: F32, O: FloatArray) -> tuple[F32, F32, F32, F32]:
    """Nearest hit with the unit sphere (local); gradient = local hit point."""
    Ox, Oy, Oz = (float(v) for v in O)
    A = cv2.multiply(Dx, Dx)
    A += cv2.multiply(Dy, Dy)
    A += cv2.multiply(Dz, Dz)
    Bh = cv2.addWeighted(Dx, Ox, Dy, Oy, 0.0)
    Bh += Dz * np.float32(Oz)
    C = Ox * Ox + Oy * Oy + Oz * Oz - 1.0
    disc = cv2.multiply(Bh, Bh)
    disc -= A * np.float32(C)
    sq = np.sqrt(disc)
    # Outside: the near root; inside (C < 0): the far one.
    tt = cv2.divide(-Bh - sq, A) if C > 0 else cv2.divide(sq - Bh, A)
    t = np.full(A.shape, np.inf, dtype=np.float32)
    np.copyto(t, tt, where=tt > RENDER_NEAR_M)
    gx = Dx * t
    gx += np.float32(Ox)
    gy = Dy * t
    gy += np.float32(Oy)
    gz = Dz * t
    gz += np.float32(Oz)
    return t, gx, gy, gz


def _hit_box(Dx: F32, Dy: F32, Dz: F32, O: FloatArray) -> tuple[F32, F32, F32, F32]:
    """Nearest hit with the cube ``[-1, 1]^3`` (slab method); gradient = the face normal."""
    tn: list[F32] = []
    tf: list[F32] = []
    for D, o in ((Dx, float(O[0])), (Dy, float(O[1])), (Dz, float(O[2]))):
        inv = 1.0 / D
        a = inv * np.float32(-1.0 - o)
        b = inv * np.float32(1.0 - o)
        tn.append(np.minimum(a, b))
        tf.append(np.maximum(a, b))
    tnear = np.maximum(np.maximum(tn[0], tn[1]), tn[2])
    tfar = np.minimum(np.minimum(tf[0], tf[1]), tf[2])
    inside = all(abs(float(v)) < 1.0 for v in O)
    th = tfar if inside else tnear
    ref = tf if inside else tn
    t = np.full(Dx.shape, np.inf, dtype=np.float32)
    np.copyto(t, th, where=(tnear <= tfar) & (th > RENDER_NEAR_M))
    g = [(ref[i] == th) * np.sign(D) * np.float32(-1.0) for i, D in enumerate((Dx, Dy, Dz))]
    return t, g[0], g[1], g[2]
