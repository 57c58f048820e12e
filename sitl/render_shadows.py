"""Cast shadows for the detailed style: is the sun hidden from a surface point by one of the turbine's solids?

The renderer's turbine pass casts, from a grid of its visible surface points (about 2,000 of them, one every few
pixels, interpolated between: soft shadow edges of a few pixels), one ray towards the sun against every solid of
the same turbine (blades onto the tower and nacelle, the nacelle onto the tower, the tower onto a blade behind
it). The turbines' shadows on the ground are drawn as polygons instead (:func:`ground_shadow_mask`): each solid's
outline projected along the sun onto the ground plane, then into the image (thin far shadows stay whole lines).
One turbine's shadow on another turbine is not cast.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.core.frames import FloatArray
from sitl.render_geometry import Kind, Primitive

#: Rays start this far along the sun direction (m): a surface does not shadow itself where it faces the sun.
SHADOW_EPS_M = 0.05
#: Surface points of one grid tested (the rest interpolated).
SHADOW_SAMPLES = 2000


def shadow_grid(
    depth: NDArray[np.float32],
    mask: NDArray[np.bool_],
    X: NDArray[np.float32],
    Y: NDArray[np.float32],
    R: FloatArray,
    c: FloatArray,
    prims: tuple[Primitive, ...],
    sun_dir_ned: FloatArray,
    samples: int = SHADOW_SAMPLES,
) -> NDArray[np.float32] | None:
    """Shadow fraction (H, W) in 0..1 of the pixels of ``mask`` (None: none shaded), from about ``samples`` rays.

    ``depth`` (H, W) camera z of the surface, ``X``/``Y`` the pixels' ray slopes (camera x / z, y / z), ``R``/``c``
    the camera's rotation (camera -> world) and centre; a regular grid of the pixels is tested, bilinear between.
    """
    h, w = depth.shape
    step = max(1, int(np.ceil(np.sqrt(h * w / samples))))
    hs, ws = (h + step - 1) // step, (w + step - 1) // step
    d = depth[::step, ::step]
    ok = mask[::step, ::step] & np.isfinite(d)
    if not ok.any():
        return None
    z = d[ok].astype(np.float64)
    pc = np.stack([X[::step, ::step][ok] * z, Y[::step, ::step][ok] * z, z], axis=1)
    occ = sun_occluded(prims, c + pc @ R.T, sun_dir_ned)
    if not occ.any():
        return None
    shade = np.zeros((hs, ws), np.float32)
    shade[ok] = occ
    if step > 1:
        shade = cv2.resize(shade, (ws * step, hs * step), interpolation=cv2.INTER_LINEAR)[:h, :w]
    return shade


def sun_occluded(prims: tuple[Primitive, ...], points_ned_m: FloatArray, sun_dir_ned: FloatArray) -> NDArray[np.bool_]:
    """(N,) whether the ray from each point (N, 3) towards the sun (unit vector) hits one of ``prims``."""
    P = np.asarray(points_ned_m, dtype=np.float64)
    out = np.zeros(len(P), dtype=bool)
    if len(P) == 0:
        return out
    s = np.asarray(sun_dir_ned, dtype=np.float64)
    # Cull by each solid's bounding sphere: the sun ray from a point must pass within its radius of the centre.
    corners = np.stack([p.corners_ned_m for p in prims])  # (K, 8, 3)
    centres = corners.mean(axis=1)
    radii = 0.5 * np.linalg.norm(corners.max(axis=1) - corners.min(axis=1), axis=1)
    rel = centres[None, :, :] - P[:, None, :]  # (N, K, 3)
    along = rel @ s
    near = (along > -radii) & (np.einsum("nkj,nkj->nk", rel, rel) - along**2 <= radii**2)
    for k in np.flatnonzero(near.any(axis=0)):
        p = prims[k]
        idx = np.flatnonzero(near[:, k] & ~out)
        if len(idx) == 0:
            continue
        O = (P[idx] - p.origin_ned_m) @ p.axes.T * p.scale  # local, scaled
        D = p.scale * (p.axes @ s)
        out[idx] = _hits(p, O, D)
    return out


def _hits(p: Primitive, O: FloatArray, D: FloatArray) -> NDArray[np.bool_]:
    Ox, Oy, Oz = O[:, 0], O[:, 1], O[:, 2]
    Dx, Dy, Dz = (float(v) for v in D)
    eps = SHADOW_EPS_M
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        if p.kind is Kind.CONE:
            k, r0 = p.k, p.r0
            q = r0 + k * Oz
            A = Dx * Dx + Dy * Dy - k * k * Dz * Dz
            Bh = Dx * Ox + Dy * Oy - k * q * Dz
            C = Ox * Ox + Oy * Oy - q * q
            sq = np.sqrt(Bh * Bh - A * C)
            hit = np.zeros(len(O), dtype=bool)
            if abs(A) < 1e-12:
                return hit
            for t in ((-Bh - sq) / A, (-Bh + sq) / A):
                z = Oz + t * Dz
                hit |= (t > eps) & (z >= 0.0) & (z <= p.length) & (r0 + k * z >= 0.0)
            if p.outer_only:  # a point inside this (overlapping) segment is on the next one: not shaded by this
                hit &= ~((C < 0.0) & (Oz >= 0.0) & (Oz <= p.length))
            return hit
        if p.kind is Kind.ELLIPSOID:
            A = Dx * Dx + Dy * Dy + Dz * Dz
            Bh = Dx * Ox + Dy * Oy + Dz * Oz
            C = Ox * Ox + Oy * Oy + Oz * Oz - 1.0
            sq = np.sqrt(Bh * Bh - A * C)
            return (-Bh + sq) / A > eps  # the far root ahead: the ray passes through (NaN: misses)
        tn = np.full(len(O), -np.inf)
        tf = np.full(len(O), np.inf)
        for o, d in ((Ox, Dx), (Oy, Dy), (Oz, Dz)):
            if abs(d) < 1e-12:
                inside = np.abs(o) <= 1.0
                tn = np.where(inside, tn, np.inf)
                continue
            a, b = (-1.0 - o) / d, (1.0 - o) / d
            tn = np.maximum(tn, np.minimum(a, b))
            tf = np.minimum(tf, np.maximum(a, b))
        return (tn <= tf) & (tf > eps)


_RING = np.linspace(0.0, 2.0 * np.pi, 12, endpoint=False)
_RING_COS, _RING_SIN = np.cos(_RING)[:, None], np.sin(_RING)[:, None]


def _clip_near(P: FloatArray, near: float) -> FloatArray:
    """Sutherland-Hodgman clip of a polygon (K, 3) in camera coordinates to ``z >= near``."""
    if P[:, 2].min() >= near:
        return P
    out = []
    for i in range(len(P)):
        a, b = P[i], P[(i + 1) % len(P)]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


def ground_shadow_mask(
    prims: tuple[Primitive, ...],
    ground_z_ned_m: float,
    sun_dir_ned: FloatArray,
    R: FloatArray,
    c: FloatArray,
    pinhole: tuple[float, float, float, float],
    w: int,
    h: int,
    near_m: float,
    supersample: int = 2,
) -> NDArray[np.float32] | None:
    """Coverage (H, W) in 0..1 of the solids' shadows on the ground plane (None: none in view).

    Each solid's shadow is the convex hull, on the ground, of its bounding corners projected along the sun (for a
    cone segment: of the two end sections' extreme points across the shadow's direction, so a tower or blade casts
    its own tapered band), clipped to the camera's near plane, projected and filled at ``supersample`` times the
    resolution, then averaged down (anti-aliased edges).
    """
    s = np.asarray(sun_dir_ned, dtype=np.float64)
    if s[2] >= -1e-6:
        return None
    fx, fy, cx, cy = pinhole
    k = int(supersample)
    mask = np.zeros((h * k, w * k), np.uint8)
    drawn = False
    for p in prims:
        if p.kind is Kind.CONE:
            ez = p.axes[2]
            p0 = p.origin_ned_m
            p1 = p0 + ez * p.length
            r0, r1 = p.r0, p.r0 + p.k * p.length
            # a cone's silhouette seen from the sun: its end sections' points round the axis
            ring = _RING_COS * p.axes[0][None, :] + _RING_SIN * (p.axes[1] / p.scale[1])[None, :]
            X = np.concatenate([p0 + r0 * ring, p1 + r1 * ring])
        else:
            X = p.corners_ned_m
        G = X - ((X[:, 2] - ground_z_ned_m) / s[2])[:, None] * s[None, :]  # along the sun onto the ground
        hull = cv2.convexHull(G[:, :2].astype(np.float32)).reshape(-1, 2).astype(np.float64)
        if len(hull) < 3:
            continue
        poly = np.column_stack([hull, np.full(len(hull), ground_z_ned_m)])
        Pc = _clip_near((poly - c) @ R, near_m)
        if len(Pc) < 3:
            continue
        uv = np.column_stack([fx * Pc[:, 0] / Pc[:, 2] + cx, fy * Pc[:, 1] / Pc[:, 2] + cy])
        if uv[:, 0].max() < -0.5 or uv[:, 0].min() > w - 0.5 or uv[:, 1].max() < -0.5 or uv[:, 1].min() > h - 0.5:
            continue
        pts = np.clip(np.rint((uv + 0.5) * k - 0.5), -1e6, 1e6).astype(np.int32)
        cv2.fillConvexPoly(mask, pts, 255)
        drawn = True
    if not drawn:
        return None
    cov = mask.astype(np.float32) * np.float32(1.0 / 255.0)
    return cv2.resize(cov, (w, h), interpolation=cv2.INTER_AREA) if k > 1 else cov
