"""Blade close-ups at a chosen apparent width, and the ridge of a heatmap across a blade.

The blade label (:func:`companion.core.heatmaps.render_heatmaps`, line class ``blade``) is the blade's
**pitch axis projected**: the skeleton segment hub -> tip, drawn as a sigma-5 px Gaussian ridge whatever the
blade's apparent width. The active search (:mod:`companion.core.search`) samples the same segment and looks
for that ridge along the segment's image normal. This module makes the close-ups that check it
(``tests/sitl/test_render_label_ridge.py``) and measures any heatmap's ridge(s) across the blade
(``results/render/ridge_v4.json``: what the shipped network does there).

:func:`blade_closeup_pose` puts the camera straight in front of the rotor (on the rotor axis' direction) facing a
point of one blade at ``span_frac`` of its length, at the distance where the blade's *rendered* chord there spans
``width_px`` pixels; :func:`axis_profiles` reads a heatmap channel (and the rendered part mask) along the
projected axis' normal at several span positions.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.core.camera import CameraIntrinsics
from companion.core.frames import FloatArray, Pose, look_at
from companion.core.skeleton import TurbineModel
from companion.errors import DataError
from sitl.appearance import SceneAppearance, TurbineStyle
from sitl.render import Part, RenderResult, blade_chord_m, render


def blade_closeup_pose(
    model: TurbineModel,
    cam: CameraIntrinsics,
    width_px: float,
    blade: int = 0,
    span_frac: float = 0.5,
    detailed: TurbineStyle | bool = False,
    side_deg: float = 0.0,
) -> Pose:
    """A camera in front of the rotor facing blade ``blade`` at ``span_frac``, the chord there ``width_px`` wide.

    ``side_deg``: the camera swung this far round the blade's axis from straight in front (the chord then shows
    foreshortened by about its cosine). ``detailed``: size from the detailed blade's planform (a
    :class:`~sitl.appearance.TurbineStyle`, or True for the default one).
    """
    sk = model.skeleton()
    hub, tip = sk.points_ned_m[2], sk.points_ned_m[3 + blade]
    target = hub + (tip - hub) * span_frac
    chord = blade_chord_m(model, span_frac, detailed)
    f = 0.5 * (cam.fx_px + cam.fy_px)
    dist = chord * f / float(width_px)
    a = model.rotor_axis_ned
    b = (tip - hub) / np.linalg.norm(tip - hub)
    c = np.cross(a, b)
    s = np.radians(side_deg)
    eye = target + dist * (np.cos(s) * a + np.sin(s) * c)
    return look_at(eye, target, up_ned=-b if abs(float(b[2])) < 0.9 else (0.0, 0.0, -1.0))


@dataclass(frozen=True)
class AxisProfiles:
    """Profiles across the projected blade axis at several span positions (image pixels, uv_px).

    ``offsets_px`` (K,) positions along the normal; ``heat`` (N, K) the channel's values; ``blade`` (N, K) bool,
    the rendered part mask is BLADE there; ``axis_uv_px`` (N, 2) the axis points; ``normal`` (N, 2).
    """

    offsets_px: FloatArray
    heat: FloatArray
    blade: NDArray[np.bool_]
    axis_uv_px: FloatArray
    normal: FloatArray

    def ridges(self, threshold: float = 0.3) -> list[FloatArray]:
        """Sub-pixel positions (px from the axis) of the local maxima above ``threshold`` of each profile."""
        out = []
        for row in self.heat:
            mid, lft, rgt = row[1:-1], row[:-2], row[2:]
            k = np.flatnonzero((mid >= lft) & (mid > rgt) & (mid >= threshold)) + 1
            den = row[k - 1] - 2.0 * row[k] + row[k + 1]
            with np.errstate(invalid="ignore", divide="ignore"):
                d = np.where(den < 0.0, np.clip(0.5 * (row[k - 1] - row[k + 1]) / den, -0.5, 0.5), 0.0)
            step = float(self.offsets_px[1] - self.offsets_px[0])
            out.append(self.offsets_px[k] + d * step)
        return out

    def silhouette(self) -> tuple[FloatArray, FloatArray]:
        """(width_px (N,), middle_px (N,)): the rendered blade's extent along each normal (NaN: no blade)."""
        step = float(self.offsets_px[1] - self.offsets_px[0])
        w = np.full(len(self.blade), np.nan)
        m = np.full(len(self.blade), np.nan)
        for i, row in enumerate(self.blade):
            k = np.flatnonzero(row)
            if len(k):
                lo, hi = self.offsets_px[k[0]] - 0.5 * step, self.offsets_px[k[-1]] + 0.5 * step
                w[i], m[i] = hi - lo, 0.5 * (lo + hi)
        return w, m


def axis_profiles(
    channel: NDArray[np.float32],
    part_mask: NDArray[np.uint8] | None,
    cam: CameraIntrinsics,
    T_world_cam: Pose,
    model: TurbineModel,
    blade: int = 0,
    span_fracs: FloatArray | None = None,
    half_length_px: float = 60.0,
    step_px: float = 0.5,
) -> AxisProfiles:
    """Profiles of ``channel`` (H, W, at ``cam``'s size) across blade ``blade``'s projected axis.

    Points of the axis at ``span_fracs`` (default 0.3..0.7) outside the image (or less than ``half_length_px``
    from its border) are left out. Pinhole projection (``cam`` without distortion).
    """
    from scipy.ndimage import map_coordinates

    sk = model.skeleton()
    hub, tip = sk.points_ned_m[2], sk.points_ned_m[3 + blade]
    fr = np.linspace(0.3, 0.7, 9) if span_fracs is None else np.asarray(span_fracs, dtype=np.float64)
    T_cw = T_world_cam.inverse()
    P = T_cw.apply(hub[None, :] + fr[:, None] * (tip - hub)[None, :])
    d = T_cw.R @ (tip - hub)
    uv = P[:, :2] / P[:, 2:3] * np.array([cam.fx_px, cam.fy_px]) + np.array([cam.cx_px, cam.cy_px])
    duv = (d[None, :2] * P[:, 2:3] - P[:, :2] * d[2]) / (P[:, 2:3] ** 2) * np.array([cam.fx_px, cam.fy_px])
    t = duv / np.linalg.norm(duv, axis=1, keepdims=True)
    n = np.stack([-t[:, 1], t[:, 0]], axis=1)
    H, W = channel.shape
    m = half_length_px
    keep = (P[:, 2] > 0.1) & (uv[:, 0] >= m) & (uv[:, 0] <= W - 1 - m) & (uv[:, 1] >= m) & (uv[:, 1] <= H - 1 - m)
    # Where the normal runs out of the image, shorten nothing: keep only well-inside points.
    uv, n = uv[keep], n[keep]
    offs = np.arange(-half_length_px, half_length_px + 0.5 * step_px, step_px)
    U = uv[:, 0:1] + offs[None, :] * n[:, 0:1]
    V = uv[:, 1:2] + offs[None, :] * n[:, 1:2]
    heat = map_coordinates(channel.astype(np.float64), [V.ravel(), U.ravel()], order=1, mode="nearest")
    if part_mask is not None:
        iu = np.clip(np.rint(U), 0, W - 1).astype(int)
        iv = np.clip(np.rint(V), 0, H - 1).astype(int)
        bl = part_mask[iv, iu] == int(Part.BLADE)
    else:
        bl = np.zeros(U.shape, dtype=bool)
    return AxisProfiles(offs, heat.reshape(U.shape), bl, uv, n)


def write_closeup_set(
    out_dir: Path | str,
    model: TurbineModel,
    cam: CameraIntrinsics,
    widths_px: tuple[float, ...],
    appearance: SceneAppearance,
    camera_effects: bool = True,
    blade: int = 0,
) -> tuple[Path, list[RenderResult], list[Pose]]:
    """Render one blade close-up per width into ``out_dir`` in the synth-data format (images/ + annotations.json).

    The labels are the ones :func:`sitl.synth_data.write_synthetic_dataset` writes (``coco_annotation``), so
    ``companion evaluate-cnn`` and the training dataset read them the usual way. Returns the annotation file,
    the renders and the camera poses. ``blade``: which blade (0..2) the close-ups face.
    """
    from sitl.synth_data import COCO_CATEGORY, coco_annotation

    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    images, anns, results, poses = [], [], [], []
    for i, w in enumerate(widths_px):
        T = blade_closeup_pose(model, cam, w, blade=blade, detailed=appearance.style or False)
        res = render(model, cam, T, appearance, camera_effects=camera_effects)
        name = f"closeup_{i:03d}_w{int(round(w))}.png"
        if not cv2.imwrite(str(out / "images" / name), cv2.cvtColor(res.image_rgb, cv2.COLOR_RGB2BGR)):
            raise DataError(f"{out / 'images' / name}: could not write the image")
        images.append({"id": i + 1, "file_name": name, "width": cam.width_px, "height": cam.height_px})
        ann = coco_annotation(i + 1, model, cam, T, res)
        ann["turbine_loc"]["view"] = "closeup"
        ann["turbine_loc"]["blade_width_px"] = float(w)
        anns.append(ann)
        results.append(res)
        poses.append(T)
    doc = {"info": {"description": "blade close-ups (sitl.closeup)"}, "categories": [COCO_CATEGORY],
           "images": images, "annotations": anns}
    path = out / "annotations.json"
    path.write_text(json.dumps(doc), encoding="utf-8")
    return path, results, poses


def measure_ridges(
    heatmaps: list[NDArray[np.float32]],
    results: list[RenderResult],
    poses: list[Pose],
    widths_px: tuple[float, ...],
    model: TurbineModel,
    cam: CameraIntrinsics,
    threshold: float = 0.3,
    blade: int = 0,
) -> list[dict[str, float | int | None]]:
    """Per close-up: how many ridges a network's blade channel shows across the blade, and where.

    ``heatmaps`` (7, H, W) at ``cam``'s size, one per close-up of :func:`write_closeup_set`. Returns per width:
    profiles read, the share with exactly one ridge / two or more / none above ``threshold``, the median offset
    of the strongest ridge from the projected axis (px, signed towards the silhouette's middle) and its median
    absolute value, and the silhouette middle's median offset from the axis.
    """
    rows: list[dict[str, float | int | None]] = []
    for heat, res, T, w in zip(heatmaps, results, poses, widths_px, strict=True):
        prof = axis_profiles(heat[2], res.part_mask, cam, T, model, blade=blade,
                             span_fracs=np.linspace(0.4, 0.6, 9), half_length_px=0.5 * w + 20.0)
        ridges = prof.ridges(threshold)
        _, middle = prof.silhouette()
        counts = np.array([len(r) for r in ridges])
        strongest = []
        for row, r in zip(prof.heat, ridges, strict=True):
            if len(r):
                vals = np.interp(r, prof.offsets_px, row)
                strongest.append(float(r[int(np.argmax(vals))]))
            else:
                strongest.append(np.nan)
        s = np.asarray(strongest)
        side = np.sign(np.nan_to_num(middle, nan=0.0))
        side[side == 0] = 1.0
        n = max(len(counts), 1)
        any_s = bool(np.isfinite(s).any())
        rows.append({
            "blade_width_px": float(w),
            "profiles": int(len(counts)),
            "one_ridge": round(float(np.sum(counts == 1)) / n, 3),
            "two_or_more": round(float(np.sum(counts >= 2)) / n, 3),
            "none": round(float(np.sum(counts == 0)) / n, 3),
            "strongest_offset_px_median": round(float(np.nanmedian(s * side)), 2) if any_s else None,
            "strongest_abs_offset_px_median": round(float(np.nanmedian(np.abs(s))), 2) if any_s else None,
            "silhouette_middle_px_median": round(float(np.nanmedian(np.abs(middle))), 2),
        })
    return rows
