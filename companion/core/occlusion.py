"""Which skeleton line samples a nearer body of the turbine covers in the image, or stands in front of.

The CNN marks each body where it sees it. Where a nearer body covers a farther one in the image (the blade
parked pointing down in front of the tower is the usual case on an inspection), the farther body is not
seen there, and the network's answer for it is the nearer body's outline: the tower line is found on the
blade, a few pixels beside the tower's axis, on every keyframe of the pass. The nearer body's own outline is
seen there against the other body, not against the sky or the ground, and the network's answers for the two
are not independent. :func:`occluded_line_samples` marks those samples for the pipeline to drop
(``[search] occlusion``: the hidden ones, or both).

Pure geometry at the pose the search runs at (pinhole, no distortion): a margin, not a measurement. Pixels are
those of ``cam`` (the heatmap image in the pipeline).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from companion.core.camera import CameraIntrinsics
from companion.core.edges import body_max_width_m, body_width_range_m
from companion.core.frames import FloatArray, Pose
from companion.core.skeleton import LINES, TurbineAppearance

#: Points along each line at which its body's image footprint is tested.
SAMPLES_PER_LINE = 64


def _widths_m(appearance: TurbineAppearance, points_ned_m: FloatArray, k: int, X: FloatArray) -> FloatArray:
    """(N,) the widest silhouette (m) of line ``k``'s body at its points ``X`` (N, 3)."""
    w = body_width_range_m(appearance, points_ned_m, np.full(len(X), k), X)[:, 1]
    return np.where(np.isfinite(w), w, body_max_width_m(appearance)[k])


def occluded_line_samples(
    cam: CameraIntrinsics,
    T_world_cam: Pose,
    points_ned_m: FloatArray,
    appearance: TurbineAppearance,
    line_index: NDArray[np.integer],
    world_ned_m: FloatArray,
    margin_px: float,
    min_depth_m: float = 0.5,
    *,
    nearer_too: bool = False,
) -> NDArray[np.bool_]:
    """(M,) line samples that a nearer body of the skeleton covers in the image at ``T_world_cam``.

    A sample of line ``k`` at depth ``z`` (camera frame, m) is hidden when another line ``k2`` that shares no
    endpoint with it passes within ``0.5 * w2 / z2 * f + margin_px`` of it in the image at a depth ``z2 < z``:
    the sample lies behind the other body's silhouette (``w2``, m: its widest there, the tower's diameter, a
    blade's chord, the nacelle's height or width, :func:`companion.core.edges.body_width_range_m`; ``f``: the
    focal length, px). A body only partly covered, with its axis still in view, keeps its samples: measured
    over nine SITL flights, dropping those too (any overlap of the two silhouettes) was worse in attitude.
    Lines that meet (the blades at the hub, the tower and the nacelle at the tower top) are not tested
    against each other. With ``nearer_too`` the nearer body's samples in front of the other are marked as
    well (the same test with the roles swapped: the other line passes within this body's half width of the
    sample, farther away). ``points_ned_m`` (6, 3): the skeleton's points; ``line_index`` (M,) and
    ``world_ned_m`` (M, 3): the samples (world NED, m). Samples behind the camera are not marked.
    """
    li = np.asarray(line_index).reshape(-1)
    out = np.zeros(len(li), dtype=bool)
    if len(li) == 0:
        return out
    X = np.asarray(world_ned_m, dtype=np.float64).reshape(-1, 3)
    pts = np.asarray(points_ned_m, dtype=np.float64)
    T_cw = T_world_cam.inverse()
    focal = np.array([cam.fx_px, cam.fy_px])
    centre = np.array([cam.cx_px, cam.cy_px])
    f = 0.5 * (cam.fx_px + cam.fy_px)
    Xc = T_cw.apply(X)
    z = Xc[:, 2]
    front = z > min_depth_m
    uv = np.full((len(li), 2), np.nan)
    uv[front] = Xc[front, :2] / z[front, None] * focal + centre
    half_w_px = np.full(len(li), np.nan)
    if nearer_too:
        for k in np.unique(li[front]):
            m = front & (li == k)
            half_w_px[m] = 0.5 * _widths_m(appearance, pts, int(k), X[m]) * f / z[m]
    s = np.linspace(0.0, 1.0, SAMPLES_PER_LINE)
    for k2, (i2, j2) in enumerate(LINES):
        P_world = pts[i2][None, :] + s[:, None] * (pts[j2] - pts[i2])[None, :]
        P = T_cw.apply(P_world)
        ok = P[:, 2] > min_depth_m
        if not ok.any():
            continue
        P, P_world = P[ok], P_world[ok]
        uv2 = P[:, :2] / P[:, 2:3] * focal + centre
        half_w2_px = 0.5 * _widths_m(appearance, pts, k2, P_world) * f / P[:, 2]
        for k, (i, j) in enumerate(LINES):
            if k == k2 or {i, j} & {i2, j2}:
                continue
            m = np.flatnonzero((li == k) & front)
            if len(m) == 0:
                continue
            d = np.linalg.norm(uv[m, None, :] - uv2[None, :, :], axis=2)  # (m, S) px
            nearer = P[None, :, 2] < z[m, None]
            covered = nearer & (d < half_w2_px[None, :] + margin_px)
            if nearer_too:
                covered |= (P[None, :, 2] > z[m, None]) & (d < half_w_px[m, None] + margin_px)
            out[m[np.any(covered, axis=1)]] = True
    return out
