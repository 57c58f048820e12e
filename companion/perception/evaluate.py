"""Evaluate skeleton CNNs on a COCO-keypoints set: MSE, landmark errors, PCK, line-centre errors, figure.

Metrics (all at the model's input resolution, e.g. 320x240):

* ``mse``: pixel-wise mean squared error of the 7 heatmaps against the sigma-5 labels (the paper's metric).
* landmark error per point class: the peak of the point channel (3x3 sub-pixel centroid) vs the true
  projection of each visible landmark; tips (one channel, three landmarks) take the 3 strongest local maxima
  matched to the true tips (Hungarian). A landmark without a peak above ``peak_threshold`` is *missed*:
  it counts as a failure in PCK and in ``detected``; ``median_px``/``p90_px`` are over detected landmarks.
* PCK@3 / PCK@10: fraction of visible landmarks found within 3 / 10 px.
* line-centre error: along each visible true line, every 4 px, the heatmap is searched along the line
  normal (+-12 px) for its maximum; samples whose maximum is >= ``peak_threshold`` are *found*; the error
  is the offset of that maximum. A line is *found* when >= 50 % of its samples are found within 5 px.

Priors for evaluation are made the training way (seeded :func:`affine_perturb` of the true landmarks).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from numpy.typing import NDArray
from scipy.ndimage import map_coordinates
from scipy.optimize import linear_sum_assignment

from companion.core.heatmaps import ProjectedSkeleton, line_channel, point_channel
from companion.core.skeleton import LINE_CLASSES, POINT_CLASSES, LineClass, PointClass
from companion.errors import DataError, ValidationError
from companion.perception.checkpoint import Checkpoint, load_checkpoint
from companion.perception.coco import LabelledImage
from companion.perception.dataset import SampleSpec, SkeletonDataset
from companion.progress import progress

log = logging.getLogger(__name__)

PCK_PX = (3.0, 10.0)
EVAL_SEED = 424242


@dataclass(frozen=True)
class EvalConfig:
    peak_threshold: float = 0.3
    line_search_px: float = 12.0
    line_step_px: float = 4.0
    line_found_px: float = 5.0
    seed: int = EVAL_SEED
    batch_size: int = 8
    figure_samples: int = 6


def _refine(h: NDArray[np.float32], x: int, y: int) -> tuple[float, float]:
    H, W = h.shape
    x0, x1, y0, y1 = max(0, x - 1), min(W, x + 2), max(0, y - 1), min(H, y + 2)
    win = h[y0:y1, x0:x1].astype(np.float64)
    s = win.sum()
    if s <= 0:
        return float(x), float(y)
    ys, xs = np.mgrid[y0:y1, x0:x1]
    return float((xs * win).sum() / s), float((ys * win).sum() / s)


def find_peaks(h: NDArray[np.float32], k: int, threshold: float, nms_px: int = 9) -> list[tuple[float, float, float]]:
    """Up to ``k`` local maxima (u, v, value) above ``threshold``, strongest first (sub-pixel refined)."""
    dil = cv2.dilate(h, np.ones((nms_px, nms_px), np.uint8))
    ys, xs = np.nonzero((h >= dil) & (h >= threshold))
    if len(xs) == 0:
        return []
    vals = h[ys, xs]
    order = np.argsort(-vals)[:k]
    return [(*_refine(h, int(xs[i]), int(ys[i])), float(vals[i])) for i in order]


def landmark_errors(
    pred: NDArray[np.float32], proj: ProjectedSkeleton, threshold: float
) -> dict[PointClass, list[float]]:
    """Per point class: one error (px) per visible true landmark, ``inf`` when missed."""
    out: dict[PointClass, list[float]] = {c: [] for c in PointClass}
    for cls in PointClass:
        idx = [i for i, c in enumerate(POINT_CLASSES) if c is cls and proj.points_in_image[i]]
        if not idx:
            continue
        peaks = find_peaks(pred[point_channel(cls)], len(idx) if cls is PointClass.TIP else 1, threshold)
        if not peaks:
            out[cls] += [np.inf] * len(idx)
            continue
        t = proj.points_uv_px[idx]
        p = np.array([[u, v] for u, v, _ in peaks])
        d = np.linalg.norm(t[:, None, :] - p[None, :, :], axis=2)
        r, c = linear_sum_assignment(d)
        errs = np.full(len(idx), np.inf)
        errs[r] = d[r, c]
        out[cls] += errs.tolist()
    return out


def line_centre_errors(
    pred: NDArray[np.float32], proj: ProjectedSkeleton, cfg: EvalConfig
) -> dict[LineClass, list[tuple[float, bool]]]:
    """Per line class, one entry per visible line: (median centre error px or inf, found?)."""
    out: dict[LineClass, list[tuple[float, bool]]] = {c: [] for c in LineClass}
    offs = np.arange(-cfg.line_search_px, cfg.line_search_px + 1e-9, 0.5)
    for seg, cls in zip(proj.lines_uv_px, LINE_CLASSES, strict=True):
        if seg is None or len(seg) < 2:
            continue
        samples, normals = [], []
        for a, b in zip(seg[:-1], seg[1:], strict=True):
            d = b - a
            L = float(np.linalg.norm(d))
            if L < 1e-6:
                continue
            n_s = max(1, int(L // cfg.line_step_px))
            f = (np.arange(n_s) + 0.5) / n_s
            samples.append(a[None] + f[:, None] * d[None])
            normals.append(np.repeat(np.array([[-d[1], d[0]]]) / L, n_s, axis=0))
        if not samples:
            continue
        s, n = np.concatenate(samples), np.concatenate(normals)
        if len(s) < 3:  # lines shorter than ~12 px are not judged
            continue
        q = s[:, None, :] + offs[None, :, None] * n[:, None, :]
        vals = map_coordinates(
            pred[line_channel(cls)], [q[..., 1].ravel(), q[..., 0].ravel()], order=1, mode="constant", cval=0.0
        ).reshape(q.shape[:2])
        best = np.argmax(vals, axis=1)
        peak = vals[np.arange(len(s)), best]
        err = np.abs(offs[best])
        ok = peak >= cfg.peak_threshold
        found = bool(np.mean(ok & (err <= cfg.line_found_px)) >= 0.5)
        out[cls].append((float(np.median(err[ok])) if np.any(ok) else np.inf, found))
    return out


def _stats(errs: list[float]) -> dict[str, Any]:
    e = np.asarray(errs, dtype=np.float64)
    det = e[np.isfinite(e)]
    res: dict[str, Any] = {"n": int(len(e)), "detected": float(len(det) / len(e)) if len(e) else None}
    res["median_px"] = float(np.median(det)) if len(det) else None
    res["p90_px"] = float(np.percentile(det, 90)) if len(det) else None
    for t in PCK_PX:
        res[f"pck@{t:g}"] = float(np.mean(e <= t)) if len(e) else None
    return res


@dataclass
class _Acc:
    sq: float = 0.0
    n_px: int = 0
    n_img: int = 0

    def __post_init__(self) -> None:
        self.points: dict[PointClass, list[float]] = {c: [] for c in PointClass}
        self.lines: dict[LineClass, list[tuple[float, bool]]] = {c: [] for c in LineClass}

    def report(self) -> dict[str, Any]:
        allp = [e for c in PointClass for e in self.points[c]]
        lines: dict[str, Any] = {}
        for c in LineClass:
            ent = self.lines[c]
            errs = [e for e, _ in ent if np.isfinite(e)]
            lines[c.name.lower()] = {
                "n": len(ent),
                "found": float(np.mean([f for _, f in ent])) if ent else None,
                "centre_error_median_px": float(np.median(errs)) if errs else None,
            }
        return {
            "images": self.n_img,
            "mse": self.sq / self.n_px if self.n_px else None,
            "landmarks": {c.name.lower(): _stats(self.points[c]) for c in PointClass} | {"all": _stats(allp)},
            "lines": lines,
        }


def _predict(ck: Checkpoint, x: torch.Tensor, use_prior: bool) -> NDArray[np.float32]:
    if not use_prior:
        x = x[:, :3]
    with torch.inference_mode():
        return ck.model(x.contiguous()).numpy()


def evaluate(
    items: list[LabelledImage],
    model: Checkpoint,
    no_prior_model: Checkpoint | None = None,
    cfg: EvalConfig | None = None,
    figure_path: Path | None = None,
    title: str = "",
    show_progress: bool = False,
) -> dict[str, Any]:
    """Metrics of one or two models on a set of labelled images (see module docstring); optional figure.

    ``show_progress``: a bar of the batches evaluated, on a terminal (:func:`companion.progress.progress`)."""
    cfg = cfg or EvalConfig()
    if not items:
        raise DataError("evaluation set is empty")
    W, H = model.config.input_width_px, model.config.input_height_px
    if no_prior_model is not None and (no_prior_model.config.input_width_px, no_prior_model.config.input_height_px) != (
        W,
        H,
    ):
        raise ValidationError("both models must have the same input size")
    ds = SkeletonDataset(
        [SampleSpec(it) for it in items], W, H, use_prior=True, train=False, seed=cfg.seed, cache_images=False
    )
    models: dict[str, tuple[Checkpoint, _Acc]] = {
        "with_prior" if model.config.use_prior else "no_prior": (model, _Acc())
    }
    if no_prior_model is not None:
        models["no_prior"] = (no_prior_model, _Acc())
    fig_rows: list[dict[str, NDArray[np.float32]]] = []
    pick = set(np.linspace(0, len(ds) - 1, min(cfg.figure_samples, len(ds))).round().astype(int).tolist())
    starts = range(0, len(ds), cfg.batch_size)
    for start in progress(starts, len(starts), f"evaluate {title}".strip(), show_progress):
        idx = list(range(start, min(len(ds), start + cfg.batch_size)))
        arrs = [ds.sample_arrays(i) for i in idx]
        x = torch.from_numpy(np.stack([np.concatenate([a[0].transpose(2, 0, 1), a[1]]) for a in arrs]))
        y = np.stack([a[2] for a in arrs])
        preds = {k: _predict(ck, x, ck.config.use_prior) for k, (ck, _) in models.items()}
        for k, (_, acc) in models.items():
            p = preds[k]
            acc.sq += float(((p - y) ** 2).sum())
            acc.n_px += int(y.size)
            acc.n_img += len(idx)
            for j, a in enumerate(arrs):
                for c, e in landmark_errors(p[j], a[3], cfg.peak_threshold).items():
                    acc.points[c] += e
                for lc, e2 in line_centre_errors(p[j], a[3], cfg).items():
                    acc.lines[lc] += e2
        for j, i in enumerate(idx):
            if i in pick:
                fig_rows.append(
                    {"rgb": arrs[j][0], "prior": arrs[j][1], "label": arrs[j][2]} | {k: preds[k][j] for k in preds}
                )
    report: dict[str, Any] = {k: acc.report() for k, (_, acc) in models.items()}
    report["models"] = {k: str(ck.path) for k, (ck, _) in models.items()}
    if "with_prior" in report and "no_prior" in report:
        a, b = report["with_prior"]["mse"], report["no_prior"]["mse"]
        report["prior_mse_improvement"] = float(1.0 - a / b) if b else None
    if figure_path is not None:
        save_figure(fig_rows, list(models), figure_path, title)
        report["figure"] = str(figure_path)
    return report


_COLOURS = np.array(
    [
        [1.0, 0.2, 0.2],  # tower: red
        [1.0, 0.9, 0.1],  # tower-hub: yellow
        [0.1, 0.9, 1.0],  # blade: cyan
        [0.3, 1.0, 0.3],  # base: green
        [1.0, 0.5, 0.0],  # top: orange
        [1.0, 0.2, 1.0],  # hub: magenta
        [1.0, 1.0, 1.0],  # tip: white
    ],
    dtype=np.float32,
)


def overlay(rgb: NDArray[np.float32], heat: NDArray[np.float32]) -> NDArray[np.float32]:
    """Heatmaps (7, H, W) painted in class colours over a dimmed grey image (H, W, 3) in 0..1."""
    grey = rgb.mean(axis=2, keepdims=True) * 0.55
    col = np.einsum("chw,ck->hwk", heat, _COLOURS)
    alpha = np.clip(heat.max(axis=0), 0, 1)[..., None]
    return np.clip(grey * (1 - alpha) + np.clip(col, 0, 1) * alpha, 0, 1)


def save_figure(rows: list[dict[str, NDArray[np.float32]]], model_keys: list[str], path: Path, title: str) -> None:
    """A Fig. 5/6-like grid: input, prior, prediction(s), label for each sampled image."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = ["input", "prior"] + [f"predicted ({k.replace('_', ' ')})" for k in model_keys] + ["label"]
    fig, axes = plt.subplots(len(rows), len(cols), figsize=(2.6 * len(cols), 2.0 * len(rows)), squeeze=False)
    for r, row in enumerate(rows):
        imgs = (
            [row["rgb"], overlay(row["rgb"], row["prior"])]
            + [overlay(row["rgb"], row[k]) for k in model_keys]
            + [overlay(row["rgb"], row["label"])]
        )
        for c, im in enumerate(imgs):
            ax = axes[r, c]
            ax.imshow(im)
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(cols[c], fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)


def evaluate_to_dir(
    model_path: Path,
    out_dir: Path,
    no_prior_model_path: Path | None = None,
    data_dirs: tuple[Path, ...] = (),
    coco: Path | None = None,
    images: Path | None = None,
    split: Path | None = None,
    cfg: EvalConfig | None = None,
    show_progress: bool = False,
) -> dict[str, Any]:
    """Evaluate on synthetic dataset folders and/or a COCO photo set; writes ``metrics.json`` + figures.

    ``show_progress``: a bar per set, on a terminal."""
    from companion.perception.coco import load_coco
    from companion.perception.train import RealPhotos, load_real

    model = load_checkpoint(model_path)
    npm = load_checkpoint(no_prior_model_path, expect_use_prior=False) if no_prior_model_path else None
    out_dir.mkdir(parents=True, exist_ok=True)
    result: dict[str, Any] = {
        "model": str(model_path),
        "no_prior_model": str(no_prior_model_path) if npm else None,
        "model_metadata_git": model.metadata.get("git_revision"),
        "sets": {},
    }
    for d in data_dirs:
        ds = load_coco(d)
        name = f"synthetic:{Path(d).name}"
        fig = out_dir / f"fig_{Path(d).name}.png"
        result["sets"][name] = evaluate(list(ds.items), model, npm, cfg, fig, name, show_progress)
        result["sets"][name]["annotation_file"] = str(ds.annotation_file)
    if coco is not None:
        if images is None:
            raise ValidationError("--coco needs --images")
        if split is not None:
            _, items = load_real(RealPhotos(coco, images, split))
            name = "photos:val"
        else:
            items = list(load_coco(coco, images).items)
            name = "photos:all"
        result["sets"][name] = evaluate(items, model, npm, cfg, out_dir / "fig_photos.png", name, show_progress)
        result["sets"][name]["annotation_file"] = str(coco)
    if not result["sets"]:
        raise ValidationError("nothing to evaluate: give --data and/or --coco/--images")
    (out_dir / "metrics.json").write_text(json.dumps(result, indent=2), encoding="utf-8")
    return result
