"""Read COCO-keypoints annotation files (synthetic data, CVAT / Label Studio exports) into typed records.

The format is the project's shared one (see the brief): one ``wind_turbine`` category with the keypoints
``base, top, hub, tip1, tip2, tip3``; one annotation per image (the turbine the prior points at); COCO
continuous coordinates (pixel centres at +0.5), converted here to ``uv_px`` (pixel centres at integers)
by subtracting 0.5. The optional per-annotation extension ``turbine_loc.lines_uv`` (5 polylines or null)
gives exact visible line parts for synthetic images.

Every problem is a :class:`~companion.errors.DataError` naming the file and the entry (index, id, field).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.core.frames import FloatArray
from companion.core.heatmaps import ProjectedSkeleton, projected_from_landmarks
from companion.core.skeleton import LINES, POINT_NAMES
from companion.errors import DataError

log = logging.getLogger(__name__)

KEYPOINT_NAMES: tuple[str, ...] = POINT_NAMES
#: COCO's 1-based skeleton of the shared format.
COCO_SKELETON: tuple[tuple[int, int], ...] = tuple((i + 1, j + 1) for i, j in LINES)
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp")


@dataclass(frozen=True)
class LabelledImage:
    """One image and its turbine landmarks.

    ``points_uv_px`` (6, 2) pixel positions in ``uv_px`` convention (NaN where not labelled, v=0);
    ``visibility`` (6,) int8 COCO flags (0 unknown, 1 labelled not visible, 2 visible);
    ``lines_uv_px``: 5 visible polylines (K, 2) or None each, when the file has the exact-lines extension,
    else None (lines are then drawn between the landmarks). ``width_px``/``height_px``: the image size
    the coordinates refer to. ``has_turbine`` False: an image with no annotation (no turbine in view).
    """

    image_id: int
    file_path: Path
    width_px: int
    height_px: int
    points_uv_px: FloatArray
    visibility: NDArray[np.int8]
    lines_uv_px: tuple[FloatArray | None, ...] | None
    has_turbine: bool
    source: str

    def projected(self) -> ProjectedSkeleton:
        """The labels as a :class:`ProjectedSkeleton` in this image's pixel coordinates."""
        vis = self.visibility == 2
        proj = projected_from_landmarks(self.points_uv_px, vis, self.width_px, self.height_px)
        if self.lines_uv_px is not None:
            from dataclasses import replace

            proj = replace(proj, lines_uv_px=self.lines_uv_px)
        return proj


@dataclass(frozen=True)
class CocoDataset:
    """All images of one annotation file, in file order."""

    annotation_file: Path
    images_dir: Path
    items: tuple[LabelledImage, ...]

    def __len__(self) -> int:
        return len(self.items)

    def subset(self, file_names: list[str] | set[str]) -> CocoDataset:
        """The images whose ``file_name`` (relative to ``images_dir``) is in ``file_names``."""
        wanted = set(file_names)
        found = {str(it.file_path.relative_to(self.images_dir)) for it in self.items}
        missing = wanted - found
        if missing:
            raise DataError(f"{self.annotation_file}: split names images not in the file: {sorted(missing)[:5]}")
        items = tuple(it for it in self.items if str(it.file_path.relative_to(self.images_dir)) in wanted)
        return CocoDataset(self.annotation_file, self.images_dir, items)


def find_annotation_file(data_dir: Path) -> Path:
    """The annotation file of a dataset folder: ``annotations.json`` (or the only ``*.json``)."""
    data_dir = Path(data_dir)
    if data_dir.is_file():
        return data_dir
    if not data_dir.is_dir():
        raise DataError(f"{data_dir}: dataset folder does not exist")
    cand = data_dir / "annotations.json"
    if cand.is_file():
        return cand
    jsons = sorted(data_dir.glob("*.json"))
    jsons = [j for j in jsons if j.name not in ("split.json", "meta.json", "manifest.json")]
    if len(jsons) == 1:
        return jsons[0]
    raise DataError(f"{data_dir}: no annotations.json (COCO keypoints) found")


def _resolve_images_dir(annotation_file: Path, images_dir: Path | None, first_name: str | None) -> Path:
    if images_dir is not None:
        if not Path(images_dir).is_dir():
            raise DataError(f"{images_dir}: image folder does not exist")
        return Path(images_dir)
    root = annotation_file.parent
    if first_name is not None and not (root / first_name).exists() and (root / "images" / first_name).exists():
        return root / "images"
    return root


def _num(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and bool(np.isfinite(v))


def load_coco(
    annotation_file: Path | str, images_dir: Path | str | None = None, check_files: bool = True
) -> CocoDataset:
    """Read and validate a COCO-keypoints file.

    Args:
        annotation_file: the JSON file (or a dataset folder holding ``annotations.json``).
        images_dir: folder the images' ``file_name`` are relative to; default the file's folder (or its
            ``images/`` sub-folder when the names resolve there).
        check_files: raise if an image file is missing.
    Raises:
        DataError: missing/unreadable file, malformed JSON or entry (names the entry and field).
    """
    path = find_annotation_file(Path(annotation_file))
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise DataError(f"{path}: annotation file does not exist") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: cannot read annotation file: {exc}") from exc
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: not valid JSON (line {exc.lineno}: {exc.msg})") from exc
    if not isinstance(doc, dict):
        raise DataError(f"{path}: top level must be a JSON object with images/annotations/categories")
    for key in ("images", "annotations", "categories"):
        if not isinstance(doc.get(key), list):
            raise DataError(f"{path}: missing or non-list field {key!r}")

    cat_ids = _check_categories(path, doc["categories"])
    images: dict[int, dict[str, Any]] = {}
    for k, im in enumerate(doc["images"]):
        where = f"{path}: images[{k}]"
        if not isinstance(im, dict):
            raise DataError(f"{where}: must be an object")
        for f in ("id", "file_name", "width", "height"):
            if f not in im:
                raise DataError(f"{where} (id {im.get('id')!r}): missing field {f!r}")
        if not isinstance(im["id"], int) or isinstance(im["id"], bool):
            raise DataError(f"{where}: field 'id' must be an integer, got {im['id']!r}")
        if not isinstance(im["file_name"], str) or not im["file_name"]:
            raise DataError(f"{where} (id {im['id']}): field 'file_name' must be a non-empty string")
        for f in ("width", "height"):
            if not isinstance(im[f], int) or isinstance(im[f], bool) or im[f] <= 0:
                raise DataError(f"{where} (id {im['id']}): field {f!r} must be a positive integer, got {im[f]!r}")
        if im["id"] in images:
            raise DataError(f"{where}: duplicate image id {im['id']}")
        images[im["id"]] = im

    anns: dict[int, dict[str, Any]] = {}
    for k, a in enumerate(doc["annotations"]):
        where = f"{path}: annotations[{k}]"
        if not isinstance(a, dict):
            raise DataError(f"{where}: must be an object")
        where = f"{where} (id {a.get('id')!r})"
        for f in ("image_id", "category_id", "keypoints"):
            if f not in a:
                raise DataError(f"{where}: missing field {f!r}")
        if a["image_id"] not in images:
            raise DataError(f"{where}: image_id {a['image_id']!r} is not in images")
        if a["category_id"] not in cat_ids:
            continue
        kp = a["keypoints"]
        if not isinstance(kp, list) or len(kp) != 3 * len(KEYPOINT_NAMES):
            n = len(kp) if isinstance(kp, list) else type(kp).__name__
            raise DataError(f"{where}: field 'keypoints' must be a list of 18 numbers (6 x [x, y, v]), got {n}")
        for j in range(len(KEYPOINT_NAMES)):
            x, y, v = kp[3 * j : 3 * j + 3]
            if v not in (0, 1, 2) or isinstance(v, bool):
                raise DataError(f"{where}: keypoints {KEYPOINT_NAMES[j]!r} visibility must be 0, 1 or 2, got {v!r}")
            if v > 0 and not (_num(x) and _num(y)):
                raise DataError(
                    f"{where}: keypoints {KEYPOINT_NAMES[j]!r} x/y must be finite numbers, got {x!r}, {y!r}"
                )
        if a["image_id"] in anns:
            log.warning("%s: image %s has several annotations; using the first", path, a["image_id"])
            continue
        anns[a["image_id"]] = a

    root = _resolve_images_dir(
        path,
        Path(images_dir) if images_dir is not None else None,
        next(iter(images.values()))["file_name"] if images else None,
    )
    items = []
    for iid, im in images.items():
        fp = root / im["file_name"]
        if check_files and not fp.is_file():
            raise DataError(f"{path}: image id {iid}: file {fp} does not exist")
        a = anns.get(iid)
        uv = np.full((6, 2), np.nan)
        vis = np.zeros(6, dtype=np.int8)
        lines = None
        if a is not None:
            kp = a["keypoints"]
            for j in range(6):
                x, y, v = kp[3 * j : 3 * j + 3]
                vis[j] = v
                if v > 0:
                    uv[j] = (float(x) - 0.5, float(y) - 0.5)
            lines = _read_lines(f"{path}: annotation id {a.get('id')!r}", a.get("turbine_loc"))
        items.append(
            LabelledImage(
                image_id=iid,
                file_path=fp,
                width_px=im["width"],
                height_px=im["height"],
                points_uv_px=uv,
                visibility=vis,
                lines_uv_px=lines,
                has_turbine=a is not None and bool(np.any(vis > 0)),
                source=str(path),
            )
        )
    return CocoDataset(path, root, tuple(items))


def _check_categories(path: Path, cats: list[Any]) -> set[int]:
    ids = set()
    for k, c in enumerate(cats):
        if not isinstance(c, dict) or "id" not in c:
            raise DataError(f"{path}: categories[{k}]: must be an object with an 'id'")
        kps = c.get("keypoints")
        if kps is None:
            continue
        if list(kps) != list(KEYPOINT_NAMES):
            raise DataError(
                f"{path}: categories[{k}] (id {c['id']}): keypoints must be {list(KEYPOINT_NAMES)}, got {kps}"
            )
        ids.add(c["id"])
    if not ids:
        raise DataError(f"{path}: no category with keypoints {list(KEYPOINT_NAMES)}")
    return ids


def _read_lines(where: str, ext: Any) -> tuple[FloatArray | None, ...] | None:
    if ext is None:
        return None
    if not isinstance(ext, dict):
        raise DataError(f"{where}: field 'turbine_loc' must be an object")
    lines = ext.get("lines_uv")
    if lines is None:
        return None
    if not isinstance(lines, list) or len(lines) != len(LINES):
        raise DataError(f"{where}: field 'turbine_loc.lines_uv' must be a list of {len(LINES)} polylines or nulls")
    out: list[FloatArray | None] = []
    for i, seg in enumerate(lines):
        if seg is None:
            out.append(None)
            continue
        try:
            arr = np.asarray(seg, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise DataError(f"{where}: turbine_loc.lines_uv[{i}] is not a list of [x, y] pairs") from exc
        if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < 2 or not np.all(np.isfinite(arr)):
            raise DataError(f"{where}: turbine_loc.lines_uv[{i}] must be >= 2 finite [x, y] pairs, got {seg!r:.80}")
        out.append(arr - 0.5)
    return tuple(out)


def write_coco(
    path: Path, items: list[tuple[str, int, int, FloatArray, NDArray[np.int8]]], lines: list[Any] | None = None
) -> None:
    """Write a minimal COCO-keypoints file: items are (file_name, width, height, uv_px (6, 2), visibility (6,)).

    Used by tests and by tools that convert labels; coordinates are written in COCO convention (+0.5).
    """
    images, anns = [], []
    for k, (name, w, h, uv, vis) in enumerate(items):
        images.append({"id": k + 1, "file_name": name, "width": int(w), "height": int(h)})
        kp: list[float] = []
        for j in range(6):
            v = int(vis[j])
            x, y = (float(uv[j, 0]) + 0.5, float(uv[j, 1]) + 0.5) if v > 0 else (0.0, 0.0)
            kp += [x, y, v]
        a: dict[str, Any] = {
            "id": k + 1,
            "image_id": k + 1,
            "category_id": 1,
            "keypoints": kp,
            "num_keypoints": int(np.sum(np.asarray(vis) > 0)),
            "bbox": [0, 0, w, h],
            "area": float(w * h),
            "iscrowd": 0,
        }
        if lines is not None and lines[k] is not None:
            a["turbine_loc"] = {"lines_uv": [None if s is None else (np.asarray(s) + 0.5).tolist() for s in lines[k]]}
        anns.append(a)
    doc = {
        "images": images,
        "annotations": anns,
        "categories": [
            {
                "id": 1,
                "name": "wind_turbine",
                "keypoints": list(KEYPOINT_NAMES),
                "skeleton": [list(p) for p in COCO_SKELETON],
            }
        ],
    }
    path.write_text(json.dumps(doc), encoding="utf-8")
