"""Heatmap metrics split by the blades' apparent width (< 10 px, 10-30 px, > 30 px) at the network's input size.

Synthetic sets written by ``sitl synth-data`` carry each image's widest visible blade's apparent chord
(``turbine_loc.blade_width_px``, :func:`sitl.synth_data.blade_width_px`). Labelled photos have landmarks only:
their width is *estimated* from the longest labelled hub-tip distance times :data:`CHORD_PER_LENGTH` (a
mid-span chord of 3-6 % of the blade length in the NREL 5-MW, DTU 10-MW and IEA 15-MW reference blades), scaled
to the network's input size. Each bin is evaluated with :func:`companion.perception.evaluate.evaluate` (the
metrics of ``companion evaluate-cnn``: MSE, landmark errors, PCK, line-centre errors and found rates).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from companion.errors import DataError
from companion.perception.coco import LabelledImage, find_annotation_file, load_coco
from companion.perception.evaluate import EvalConfig, evaluate

#: Apparent mid-span chord over the blade's length, for photos without 3D labels.
CHORD_PER_LENGTH = 0.045
#: The bins: name, lower (inclusive) and upper (exclusive) width in px.
BINS: tuple[tuple[str, float, float], ...] = (("<10px", 0.0, 10.0), ("10-30px", 10.0, 30.0), (">30px", 30.0, math.inf))


def synthetic_widths(annotation_file: Path) -> dict[str, float | None]:
    """file name -> ``turbine_loc.blade_width_px`` (None: no blade seen, or a file without the field)."""
    path = find_annotation_file(annotation_file)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise DataError(f"{path}: cannot read the annotations ({exc})") from None
    names = {im["id"]: im["file_name"] for im in doc.get("images", [])}
    out: dict[str, float | None] = {}
    for a in doc.get("annotations", []):
        w = (a.get("turbine_loc") or {}).get("blade_width_px")
        out[Path(names[a["image_id"]]).name] = None if w is None else float(w)
    return out


def estimated_width(item: LabelledImage, input_size: tuple[int, int]) -> float | None:
    """A photo's blade width estimate (px at ``input_size``) from its labelled hub and tips (None: not labelled)."""
    uv = item.points_uv_px
    if not np.all(np.isfinite(uv[2])):
        return None
    lengths = [float(np.linalg.norm(uv[k] - uv[2])) for k in (3, 4, 5) if np.all(np.isfinite(uv[k]))]
    if not lengths:
        return None
    scale = math.sqrt(input_size[0] / item.width_px * input_size[1] / item.height_px)
    return max(lengths) * CHORD_PER_LENGTH * scale


def _bin(width: float | None) -> str:
    if width is None:
        return "no_blade"
    return next(name for name, lo, hi in BINS if lo <= width < hi)


def evaluate_by_width(
    checkpoint: Any, items: list[LabelledImage], widths: list[float | None], cfg: EvalConfig | None = None
) -> dict[str, Any]:
    """Metrics per width bin (and over all images) of ``checkpoint`` on ``items`` with their ``widths``."""
    bins: dict[str, list[LabelledImage]] = {}
    for it, w in zip(items, widths, strict=True):
        bins.setdefault(_bin(w), []).append(it)
    out: dict[str, Any] = {"all": _summary(evaluate(items, checkpoint, cfg=cfg))}
    for name in [b[0] for b in BINS] + ["no_blade"]:
        if bins.get(name):
            out[name] = _summary(evaluate(bins[name], checkpoint, cfg=cfg))
    return out


def _summary(rep: dict[str, Any]) -> dict[str, Any]:
    m = rep.get("with_prior") or rep.get("no_prior") or {}
    lines = m.get("lines", {})
    return {
        "images": m.get("images"),
        "mse": m.get("mse"),
        "landmarks_all": m.get("landmarks", {}).get("all"),
        "tip": m.get("landmarks", {}).get("tip"),
        "hub": m.get("landmarks", {}).get("hub"),
        "blade_line": lines.get("blade"),
        "tower_line": lines.get("tower"),
    }


def load_set(annotation_file: Path, images: Path | None = None) -> list[LabelledImage]:
    return list(load_coco(annotation_file, images).items)
