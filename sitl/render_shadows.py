"""Cast shadows for the detailed style: is the sun hidden from a surface point by one of the turbine's solids?

The renderer's turbine pass casts, from a grid of its visible surface points (about 2,000 of them, one every few
pixels, interpolated between: soft shadow edges of a few pixels), one ray towards the sun against every solid of
the same turbine (blades onto the tower and nacelle, the nacelle onto the tower, the tower onto a blade behind
it). The turbines' shadows on the ground are sampled the same way over the screen box of their footprint
(:func:`footprint_box`); one turbine's shadow on another turbine is not cast.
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


def footprint_box(
    prims: tuple[Primitive, ...],
    ground_z_ned_m: float,
    sun_dir_ned: FloatArray,
    R: FloatArray,
    c: FloatArray,
    pinhole: tuple[float, float, float, float],
    w: int,
    h: int,
    near_m: float,
) -> tuple[int, int, int, int] | None:
    """Pixel box ``(u0, u1, v0, v1)`` holding the solids and their shadows on the ground plane (None: off-image).

    The solids' corners and their projections along the sun onto the ground; the whole image when one of them is
    behind the camera.
    """
    fx, fy, cx, cy = pinhole
    s = np.asarray(sun_dir_ned, dtype=np.float64)
    if s[2] >= -1e-6:
        return None
    X = np.concatenate([p.corners_ned_m for p in prims])
    G = X - ((X[:, 2] - ground_z_ned_m) / s[2])[:, None] * s[None, :]
    Pc = (np.concatenate([X, G]) - c) @ R
    if np.any(Pc[:, 2] < near_m):
        return 0, w, 0, h
    u = fx * Pc[:, 0] / Pc[:, 2] + cx
    v = fy * Pc[:, 1] / Pc[:, 2] + cy
    u0, u1 = int(np.clip(np.floor(u.min()), 0, w)), int(np.clip(np.ceil(u.max()) + 1, 0, w))
    v0, v1 = int(np.clip(np.floor(v.min()), 0, h)), int(np.clip(np.ceil(v.max()) + 1, 0, h))
    return None if u0 >= u1 or v0 >= v1 else (u0, u1, v0, v1)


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
