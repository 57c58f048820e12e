"""Cast shadows for the detailed style: is the sun hidden from a surface point by one of the turbine's solids?

The renderer's turbine pass casts, from a grid of its visible surface points (about 2,500 of them, one every few
pixels, interpolated between: soft shadow edges of a few pixels), one ray towards the sun against every solid of
the same turbine (blades onto the tower and nacelle, the nacelle onto the tower, the tower onto a blade behind
it). Shadows of one turbine on another and on the ground are not cast.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from companion.core.frames import FloatArray
from sitl.render_geometry import Kind, Primitive

#: Rays start this far along the sun direction (m): a surface does not shadow itself where it faces the sun.
SHADOW_EPS_M = 0.05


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
