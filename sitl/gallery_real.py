"""Synthetic frames beside real photos at similar views: ``sitl gallery --real-photos DIR``.

The photo folder's ``VIEWS.tsv`` (``saved_name``, ``view``, ``viewpoint``, ``background``: free-text descriptions
such as ``whole, offshore farm`` / ``sea level`` / ``sea, stormy clouds``) is read, and for each photo a
synthetic frame is rendered with the detailed style from a view of the same kind, chosen by keywords:

- turbine and surface: ``offshore`` / ``sea`` -> the offshore example over the sea, else the onshore one on land;
  ``several`` / ``farm`` / ``many`` / ``row`` -> neighbours behind it;
- viewpoint: ``sea level`` / ``ground`` -> a few metres up, the whole turbine in view from 0.85-1.2 times the
  distance that fits it; ``looking up`` / ``low angle`` -> from near the tower foot up at the hub; ``aerial`` /
  ``drone oblique`` -> 80-150 m above the hub, looking down; ``close`` / ``partial`` -> the hub from 25-40 m;
- weather: ``overcast`` -> overcast; ``cloud`` / ``storm`` -> broken cloud; ``sunset`` / ``low sun`` / ``dusk`` ->
  a low sun; ``clear`` / ``blue sky`` -> clear. The sun is put within 70 deg of the camera's back (where
  photographers keep it; a drone's frames have it anywhere).

Writes ``gallery_real.png`` (pairs: photo | synthetic, centre-cropped to the frame's 4:3) and
``gallery_real_synthetic.png`` (the synthetic frames alone, in the same order). The photos are read, never
copied elsewhere.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.core.camera import CameraIntrinsics
from companion.core.frames import Pose, look_at
from companion.core.skeleton import TurbineModel
from companion.errors import DataError
from sitl.appearance import SceneAppearance, SurfaceKind, sample_appearance
from sitl.render import render
from sitl.synth_data import example_turbines, randomize_turbine


@dataclass(frozen=True)
class RealPair:
    """One photo and the synthetic frame rendered for it."""

    name: str
    description: str
    photo_rgb: NDArray[np.uint8]
    synthetic_rgb: NDArray[np.uint8]


def _has(text: str, *words: str) -> bool:
    return any(w in text for w in words)


def _weather(app: SceneAppearance, text: str, rng: np.random.Generator) -> SceneAppearance:
    if _has(text, "overcast"):
        g = float(rng.uniform(0.6, 0.78))
        return replace(app, cloud_cover=0.95, sun_strength=0.12, ambient=0.85, sky_zenith_rgb=(g * 0.93, g * 0.95, g),
                       sky_horizon_rgb=(min(1.0, g + 0.12),) * 3, cloud_rgb=(g + 0.1, g + 0.1, g + 0.12))
    if _has(text, "sunset", "low sun", "dusk"):
        return replace(app, sun_elevation_deg=float(rng.uniform(3.0, 10.0)), sky_horizon_rgb=(0.95, 0.72, 0.5),
                       sky_zenith_rgb=(0.3, 0.42, 0.7), cloud_cover=0.2)
    if _has(text, "cloud", "storm"):
        return replace(app, cloud_cover=float(rng.uniform(0.5, 0.75)), sun_strength=max(app.sun_strength, 0.6))
    if _has(text, "clear", "blue sky"):
        z = float(rng.uniform(0.8, 1.1))
        return replace(app, cloud_cover=float(rng.uniform(0.0, 0.15)), sun_strength=max(app.sun_strength, 0.7),
                       sun_elevation_deg=max(app.sun_elevation_deg, 25.0), sky_zenith_rgb=(0.2 * z, 0.42 * z, 0.85),
                       sky_horizon_rgb=(0.7, 0.8, 0.93))
    return app


def _view(model: TurbineModel, cam: CameraIntrinsics, text: str, rng: np.random.Generator) -> Pose:
    pts = model.skeleton().points_ned_m
    base, hub = pts[0], pts[2]
    up = np.array([0.0, 0.0, -1.0])
    yaw = np.radians(model.nacelle_yaw_deg)
    a = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    s = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    hub_h = float(base[2] - hub[2])
    vfov = 2.0 * np.arctan(cam.height_px / (2.0 * cam.fy_px))
    fit = (hub_h + model.blade_length_m) / (2.0 * np.tan(vfov / 2.0))
    sw = float(rng.uniform(-0.5, 0.5))
    d_h = np.cos(sw) * a + np.sin(sw) * s  # mostly from in front of the rotor
    mid = base + up * (0.5 * (hub_h + model.blade_length_m) * 0.95)
    if _has(text, "looking up", "low angle"):
        eye = base + d_h * (0.45 * hub_h) + up * 1.7
        return look_at(eye, hub + up * 0.1 * model.blade_length_m)
    if _has(text, "close", "partial"):
        eye = hub + d_h * float(rng.uniform(25.0, 40.0)) + up * float(rng.uniform(-5.0, 10.0))
        return look_at(eye, hub)
    if _has(text, "aerial", "drone"):
        eye = mid + d_h * (fit * float(rng.uniform(1.6, 2.4))) + up * (hub_h * 0.5 + float(rng.uniform(80.0, 150.0)))
        return look_at(eye, mid)
    eye = base + d_h * (fit * float(rng.uniform(0.85, 1.2))) + up * float(rng.uniform(2.0, 10.0))
    return look_at(eye, mid)


def _farm(model: TurbineModel, rng: np.random.Generator, behind: NDArray[np.float64]) -> list[TurbineModel]:
    """Neighbours behind the labelled turbine, 1-8 rotor diameters farther and spread across the view."""
    out = [model]
    d_rotor = 2.0 * model.blade_length_m
    across = np.array([-behind[1], behind[0]])
    for k in range(6):
        back = d_rotor * float(rng.uniform(1.0, 8.0))
        off = behind[:2] * back + across * back * float(rng.uniform(-0.5, 0.5))
        out.append(replace(model, base_ned_m=(float(off[0]), float(off[1]), 0.0),
                           rotor_phase_deg=float(rng.uniform(0.0, 120.0)), name=f"{model.name}-n{k}"))
    return out


def _crop43(rgb: NDArray[np.uint8], w: int, h: int) -> NDArray[np.uint8]:
    H, W = rgb.shape[:2]
    if W * h > H * w:
        cw = H * w // h
        rgb = rgb[:, (W - cw) // 2 : (W - cw) // 2 + cw]
    else:
        ch = W * h // w
        rgb = rgb[(H - ch) // 2 : (H - ch) // 2 + ch]
    return cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)


def real_pairs(photos_dir: Path | str, seed: int = 0, width: int = 320, height: int = 240) -> list[RealPair]:
    """Each photo of ``photos_dir/VIEWS.tsv`` with a synthetic frame of a similar view (module docstring)."""
    folder = Path(photos_dir)
    views = folder / "VIEWS.tsv"
    try:
        rows = list(csv.DictReader(views.read_text(encoding="utf-8").splitlines(), delimiter="\t"))
    except OSError as exc:
        raise DataError(f"{views}: cannot read the photo descriptions ({exc.strerror})") from None
    if not rows or "saved_name" not in rows[0]:
        raise DataError(f"{views}: expected a tab-separated file with a 'saved_name' column")
    ex = example_turbines()
    pairs: list[RealPair] = []
    for i, row in enumerate(rows):
        text = " ".join(str(row.get(k, "")) for k in ("view", "viewpoint", "background")).lower()
        img = cv2.imread(str(folder / row["saved_name"]), cv2.IMREAD_COLOR)
        if img is None:
            raise DataError(f"{folder / row['saved_name']}: cannot read the photo")
        rng = np.random.default_rng([seed, i])
        sea = _has(text, "offshore", "sea")
        model = randomize_turbine(ex["offshore" if sea else "onshore"], rng, (0.0, 0.0, 0.0))
        fov = 70.0 if _has(text, "drone", "aerial", "close") else 55.0
        cam = CameraIntrinsics.from_fov(width, height, fov)
        T = _view(model, cam, text, rng)
        app = sample_appearance(rng, SurfaceKind.SEA if sea else SurfaceKind.LAND, detailed=True)
        # Photographers mostly shoot with the sun behind them: the sun within 70 deg of the camera's back.
        fwd = T.R[:, 2]
        sun_az = float(np.degrees(np.arctan2(-fwd[1], -fwd[0]))) + float(rng.uniform(-70.0, 70.0))
        app = replace(app, blade_pitch_deg=float(rng.uniform(-2.0, 8.0)), sun_azimuth_deg=sun_az % 360.0)
        app = _weather(app, text, rng)
        turbines = [model]
        if _has(text, "several", "farm", "many", "row"):
            back = model.skeleton().points_ned_m[0] - T.t
            back = back / max(float(np.linalg.norm(back[:2])), 1e-6)
            turbines = _farm(model, rng, back)
        syn = render(turbines, cam, T, app).image_rgb
        photo = _crop43(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), width, height)
        desc = " / ".join(str(row.get(k, "")) for k in ("view", "viewpoint", "background"))
        pairs.append(RealPair(row["saved_name"], desc, photo, syn))
    return pairs


def write_real_sheet(pairs: list[RealPair], out_dir: Path | str, pairs_per_row: int = 2) -> tuple[Path, Path]:
    """``gallery_real.png`` (photo | synthetic pairs, numbered) and ``gallery_real_synthetic.png`` (synthetic only)."""
    from sitl.gallery import _caption, _write_sheet

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tiles: list[NDArray[np.uint8]] = []
    syn_only: list[NDArray[np.uint8]] = []
    for k, p in enumerate(pairs):
        a, b = p.photo_rgb.copy(), p.synthetic_rgb.copy()
        _caption(a, f"{k + 1:02d} real: {p.description[:44]}")
        _caption(b, f"{k + 1:02d} synthetic")
        tiles += [a, b]
        syn_only.append(b)
    sheet, syn = out / "gallery_real.png", out / "gallery_real_synthetic.png"
    _write_sheet(sheet, tiles, 2 * pairs_per_row)
    _write_sheet(syn, syn_only, 2 * pairs_per_row)
    return sheet, syn
