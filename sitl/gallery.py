"""A contact sheet of synthetic views with their exact labels overlaid, and the renderer's benchmark.

:func:`make_gallery` renders >= 16 varied views of one example turbine (whole turbine from several
sides and distances, close partial views of the tower, blades, hub and nacelle, different skies and
surfaces), overlays each image's label heatmaps (colourised lines and points from
:func:`companion.core.heatmaps.render_heatmaps`), and writes ``gallery.png`` and ``gallery.json``
(per-image render times, images/s), plus ``gallery_plain.png`` (the same views without labels).

:func:`benchmark_render` measures images/s on one core at several resolutions (warm-up first) over
sampled scenes, with and without the camera effects (blur, noise, JPEG).
"""

from __future__ import annotations

import json
import logging
import os
import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.core.camera import CameraIntrinsics
from companion.core.frames import Pose, look_at, so3_exp
from companion.core.heatmaps import LABEL_SIGMA_PX, project_skeleton, render_heatmaps
from companion.core.skeleton import TurbineModel
from companion.errors import DataError, ValidationError
from sitl.appearance import SurfaceKind, sample_appearance
from sitl.render import Part, render
from sitl.synth_data import ViewKind, example_turbines, sample_scene, sample_view

log = logging.getLogger(__name__)

#: Overlay colours (RGB 0..255) of the 7 heatmap channels: tower, tower-hub, blade lines; base, top, hub, tip.
CHANNEL_COLOURS: tuple[tuple[int, int, int], ...] = (
    (255, 60, 60),
    (255, 210, 0),
    (0, 210, 255),
    (255, 0, 255),
    (255, 130, 0),
    (0, 255, 70),
    (40, 90, 255),
)


@dataclass(frozen=True)
class GalleryResult:
    """What :func:`make_gallery` wrote and how fast it rendered."""

    sheet_path: Path
    json_path: Path
    n_images: int
    mean_render_ms: float
    images_per_s: float


@dataclass(frozen=True)
class _View:
    name: str
    kind: ViewKind
    T_world_cam: Pose
    distance_m: float


def _curated_views(model: TurbineModel, cam: CameraIntrinsics) -> list[_View]:
    """Hand-placed views covering whole, far and close partial cases from every side."""
    pts = model.skeleton().points_ned_m
    base, top, hub, tips = pts[0], pts[1], pts[2], pts[3:]
    up = np.array([0.0, 0.0, -1.0])
    yaw = np.radians(model.nacelle_yaw_deg)
    a = np.array([np.cos(yaw), np.sin(yaw), 0.0])  # rotor faces this way (horizontal)
    s = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    hub_h = float(base[2] - hub[2])
    vfov = 2.0 * np.arctan(cam.height_px / (2.0 * cam.fy_px))
    D = (hub_h + model.blade_length_m) / (2.0 * np.tan(vfov / 2.0)) * 1.15
    mid = base + up * (0.55 * hub_h)
    L = model.blade_length_m
    low_tip = tips[int(np.argmax(tips[:, 2]))]  # the lowest blade tip
    high_tip = tips[int(np.argmin(tips[:, 2]))]
    ap = model.appearance

    def v(name: str, kind: ViewKind, eye: np.ndarray, target: np.ndarray, roll_deg: float = 0.0) -> _View:
        T = look_at(eye, target)
        if roll_deg:
            T = Pose(T.R @ so3_exp([0.0, 0.0, np.radians(roll_deg)]), T.t)
        return _View(name, kind, T, float(np.linalg.norm(eye - target)))

    W, P = ViewKind.WHOLE, ViewKind.PARTIAL
    blade_mid = hub + 0.5 * (high_tip - hub)
    return [
        v("whole, front", W, mid + a * D + up * 10.0, mid),
        v("whole, side", W, mid + s * D + up * 25.0, mid),
        v("whole, rear quarter", W, mid - a * 0.75 * D + s * 0.65 * D + up * 40.0, mid),
        v("whole, from low", W, base + (a + s) * 0.5 * D + up * 3.0, mid + up * 0.3 * hub_h),
        v("far, 250 m", W, base + (a * 0.6 - s * 0.8) * 250.0 + up * 60.0, mid),
        v("tower base", P, base + (a - s) * (ap.tower_base_diameter_m * 2.5) + up * 4.0, base + up * 8.0),
        v("tower, mid", P, base - a * 12.0 + s * 4.0 + up * 0.45 * hub_h, base + up * 0.45 * hub_h, 8.0),
        v("hub, front", P, hub + a * (4.0 * ap.hub_diameter_m) + s * 3.0 + up * 2.0, hub),
        v("nacelle, above", P, top - a * ap.nacelle_length_m + s * 6.0 + up * 18.0, top + up * 2.0),
        v("nacelle, rear", P, top - a * (ap.nacelle_length_m + 12.0) - s * 5.0 + up * 4.0, hub),
        v("blade root", P, hub + a * 14.0 + (high_tip - hub) * 0.25 + s * 3.0, hub + (high_tip - hub) * 0.25),
        v("blade, mid", P, blade_mid + a * 16.0 - s * 2.0, blade_mid, -10.0),
        v("blade tip", P, low_tip + a * 10.0 + s * 3.0 + up * 3.0, hub + (low_tip - hub) * 0.92),
        v("blade from behind", P, blade_mid - a * 18.0 + up * 3.0, blade_mid),
        v("along a blade", P, hub + a * 6.0 + (low_tip - hub) * 0.15 + s * 2.0, low_tip),
        v("under the rotor", P, low_tip + a * 2.0 + s * 14.0 + up * -6.0, hub, 15.0),
        v("tower & blade", P, base + a * 0.75 * L + s * 20.0 + up * 0.5 * hub_h, low_tip + up * 5.0),
        v("edge-on rotor", W, hub + s * 0.9 * D + up * 5.0, hub - up * 0.2 * hub_h),
    ]


def _overlay(image_rgb: NDArray[np.uint8], heat: NDArray[np.float32], alpha: float = 0.65) -> NDArray[np.uint8]:
    """Blend the 7 heatmap channels onto the image in :data:`CHANNEL_COLOURS`."""
    out = image_rgb.astype(np.float32)
    for ch, col in zip(heat, CHANNEL_COLOURS, strict=True):
        if not np.any(ch > 0.0):
            continue
        a = (ch * alpha)[..., None]
        out = out * (1.0 - a) + a * np.asarray(col, dtype=np.float32)
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def _caption(img: NDArray[np.uint8], text: str) -> None:
    scale = max(0.35, img.shape[1] / 900.0)
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cv2.rectangle(img, (0, 0), (tw + 6, th + base + 6), (0, 0, 0), -1)
    cv2.putText(img, text, (3, th + 3), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)


def make_gallery(
    out_dir: Path | str,
    seed: int = 0,
    turbine: str = "onshore",
    width: int = 320,
    height: int = 240,
    n_random: int = 6,
    columns: int = 6,
    detailed: bool = False,
) -> GalleryResult:
    """Render the contact sheet ``out_dir/gallery.png`` and ``out_dir/gallery.json``.

    Args:
        out_dir: output folder (created).
        seed: appearance and random-view seed.
        turbine: ``onshore`` or ``offshore`` (the example turbines).
        width, height: size of each view.
        n_random: extra views from :func:`sitl.synth_data.sample_view` after the hand-placed ones.
        columns: tiles per row of the sheet.
        detailed: the detailed turbine style and its appearance draws (``sample_appearance(detailed=True)``).
    """
    models = example_turbines()
    if turbine not in models:
        raise ValidationError(f"turbine must be one of {sorted(models)}, got {turbine!r}")
    if n_random < 0 or columns < 1:
        raise ValidationError("n_random must be >= 0 and columns >= 1")
    model = models[turbine]
    surface = SurfaceKind.SEA if turbine == "offshore" else SurfaceKind.LAND
    rng = np.random.default_rng(seed)
    cam = CameraIntrinsics.from_fov(width, height, 70.0)
    views = _curated_views(model, cam)
    for i in range(n_random):
        vs = sample_view(rng, model, cam, ViewKind.PARTIAL if i % 2 else ViewKind.WHOLE)
        views.append(_View(f"random {vs.kind.value}, {vs.target_part.name.lower()}", vs.kind, vs.T_world_cam,
                           vs.distance_m))
    sk = model.skeleton()
    tiles: list[NDArray[np.uint8]] = []
    plain: list[NDArray[np.uint8]] = []
    records: list[dict[str, Any]] = []
    # Warm-up (caches, noise bank) so the first timing is not an outlier.
    render(model, cam, views[0].T_world_cam, sample_appearance(np.random.default_rng(seed), surface))
    for i, view in enumerate(views):
        other = SurfaceKind.LAND if surface is SurfaceKind.SEA else SurfaceKind.SEA
        app = sample_appearance(rng, other if i % 5 == 4 else surface, detailed=detailed)
        t0 = time.perf_counter()
        res = render(model, cam, view.T_world_cam, app)
        ms = (time.perf_counter() - t0) * 1000.0
        heat = render_heatmaps(project_skeleton(cam, view.T_world_cam, sk), LABEL_SIGMA_PX)
        tile = _overlay(res.image_rgb, heat)
        _caption(tile, f"{i + 1:02d} {view.name}, {view.distance_m:.0f} m")
        tiles.append(tile)
        plain.append(res.image_rgb)
        counts = np.bincount(res.part_mask.ravel(), minlength=len(Part))
        records.append(
            {
                "index": i + 1,
                "name": view.name,
                "kind": view.kind.value,
                "distance_m": round(view.distance_m, 2),
                "surface": app.surface.value,
                "render_ms": round(ms, 3),
                "part_fraction": {p.name.lower(): round(float(counts[p]) / counts.sum(), 4) for p in Part},
            }
        )
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DataError(f"{out}: cannot create the output folder ({exc.strerror})") from None
    sheet_path = out / "gallery.png"
    _write_sheet(sheet_path, tiles, columns)
    _write_sheet(out / "gallery_plain.png", plain, columns)
    ms_all = np.array([r["render_ms"] for r in records])
    mean_ms = float(ms_all.mean())
    summary = {
        "turbine": model.name,
        "seed": seed,
        "detailed": detailed,
        "width": width,
        "height": height,
        "n_images": len(records),
        "mean_render_ms": round(mean_ms, 3),
        "median_render_ms": round(float(np.median(ms_all)), 3),
        "images_per_s": round(1000.0 / mean_ms, 2),
        "cv2_threads": cv2.getNumThreads(),
        "note": "render_ms: full render() incl. camera effects and JPEG round trip; labels and overlay excluded",
        "images": records,
    }
    json_path = out / "gallery.json"
    json_path.write_text(json.dumps(summary, indent=2), encoding="utf-8")
    return GalleryResult(sheet_path, json_path, len(records), mean_ms, 1000.0 / mean_ms)


def _write_sheet(path: Path, tiles: list[NDArray[np.uint8]], columns: int) -> None:
    rows = []
    blank = np.zeros_like(tiles[0])
    for r0 in range(0, len(tiles), columns):
        row = tiles[r0 : r0 + columns]
        row += [blank] * (columns - len(row))
        rows.append(np.hstack(row))
    if not cv2.imwrite(str(path), cv2.cvtColor(np.vstack(rows), cv2.COLOR_RGB2BGR)):
        raise DataError(f"{path}: could not write the contact sheet")


# ---- benchmark ---------------------------------------------------------------------------------------------
def benchmark_render(
    sizes: tuple[tuple[int, int], ...] = ((320, 240), (640, 480)),
    n_scenes: int = 60,
    warmup: int = 8,
    repeats: int = 2,
    seed: int = 0,
    detailed: bool = False,
    close_fraction: float = 0.0,
) -> dict[str, Any]:
    """Images/s of :func:`sitl.render.render` on one core, per image size, over sampled scenes.

    ``detailed``: also measure the same scenes with the detailed turbine style (entries ``WxH detailed``), each
    scene rendered classic then detailed in turn: a baseline in the same process under the same load.
    ``close_fraction``: the scenes' share of close-range views (:func:`sitl.synth_data.sample_scene`).

    Each size renders the same ``n_scenes`` scenes (:func:`sitl.synth_data.sample_scene`: whole and
    close partial views, both example turbines and random sizes, some wind farms and distorted lenses)
    ``repeats`` times after ``warmup`` renders; reports the full pipeline (``render()`` incl. camera
    effects and JPEG) and the geometry + shading part alone, as wall-clock images/s and as process
    CPU time (``cpu_images_per_s``: what one otherwise idle core would give on a shared machine).
    Sets OpenCV to one thread.
    """
    if n_scenes < 1 or warmup < 0 or repeats < 1:
        raise ValidationError("n_scenes and repeats must be >= 1, warmup >= 0")
    cv2.setNumThreads(1)
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover - torch is a dependency, but the renderer does not need it
        pass
    results: dict[str, Any] = {}
    variants = (False, True) if detailed else (False,)
    for w, h in sizes:
        sets = {
            det: [sample_scene(np.random.default_rng([seed, i]), w, h, close_fraction=close_fraction, detailed=det)
                  for i in range(n_scenes)]
            for det in variants
        }
        for k in range(warmup):
            for det in variants:
                s = sets[det][k % n_scenes]
                render(list(s.turbines), s.cam, s.view.T_world_cam, s.appearance)
        entries: dict[bool, dict[str, Any]] = {det: {} for det in variants}
        for mode, fx in (("full", True), ("render_only", False)):
            times: dict[bool, list[float]] = {det: [] for det in variants}
            cpu: dict[bool, float] = {det: 0.0 for det in variants}
            for _ in range(repeats):
                for i in range(n_scenes):
                    for det in variants:  # interleaved: both variants see the same machine load
                        s = sets[det][i]
                        c0, t0 = time.process_time(), time.perf_counter()
                        render(list(s.turbines), s.cam, s.view.T_world_cam, s.appearance, camera_effects=fx)
                        times[det].append(time.perf_counter() - t0)
                        cpu[det] += time.process_time() - c0
            for det in variants:
                cpu_ms = cpu[det] * 1000.0 / len(times[det])
                ms = np.array(times[det]) * 1000.0
                entries[det][mode] = {
                    "images_per_s": round(1000.0 / float(ms.mean()), 2),
                    "cpu_images_per_s": round(1000.0 / cpu_ms, 2),
                    "cpu_ms": round(cpu_ms, 3),
                    "mean_ms": round(float(ms.mean()), 3),
                    "median_ms": round(float(np.median(ms)), 3),
                    "p90_ms": round(float(np.percentile(ms, 90)), 3),
                    "max_ms": round(float(ms.max()), 3),
                    "n": int(len(ms)),
                }
        for det in variants:
            scenes = sets[det]
            entry = entries[det]
            entry["kinds"] = {k.value: sum(1 for s in scenes if s.view.kind is k) for k in ViewKind}
            entry["distorted"] = sum(1 for s in scenes if s.cam.has_distortion)
            entry["wind_farms"] = sum(1 for s in scenes if len(s.turbines) > 1)
            results[f"{w}x{h}" + (" detailed" if det else "")] = entry
    return {
        "benchmark": "sitl.render.render, one core",
        "seed": seed,
        "n_scenes": n_scenes,
        "warmup": warmup,
        "repeats": repeats,
        "close_fraction": close_fraction,
        "cv2_threads": cv2.getNumThreads(),
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "load_average_1min": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
        "cpu_count": os.cpu_count(),
        "machine": platform.processor() or platform.machine(),
        "results": results,
    }
