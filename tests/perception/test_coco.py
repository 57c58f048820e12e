from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from companion.errors import DataError
from companion.perception.coco import load_coco

FIX = Path(__file__).resolve().parents[1] / "fixtures"


def test_small_fixture_loads_with_pixel_centre_conversion() -> None:
    ds = load_coco(FIX / "coco_small")
    assert len(ds) == 2
    a, b = ds.items
    assert a.file_path.is_file()
    np.testing.assert_allclose(a.points_uv_px[1], [31.0, 15.0])  # COCO (31.5, 15.5) -> uv_px
    assert a.visibility.tolist() == [1, 2, 2, 2, 2, 2]
    assert a.lines_uv_px is None
    proj = a.projected()
    assert not proj.points_in_image[0]  # v=1: labelled, not visible -> no point label
    assert proj.lines_uv_px[0] is not None  # ... but the tower line is drawn
    assert np.isnan(b.points_uv_px[3]).all() and b.visibility[3] == 0
    assert b.lines_uv_px is not None and b.lines_uv_px[2] is None
    first = b.lines_uv_px[0]
    assert first is not None
    np.testing.assert_allclose(first[0], [30.0, 47.0])


def test_malformed_entry_is_named() -> None:
    with pytest.raises(DataError, match=r"coco_malformed.json: annotations\[1\] \(id 11\): field 'keypoints'"):
        load_coco(FIX / "coco_malformed.json", FIX / "coco_small" / "images")


def _write(tmp: Path, doc: object) -> Path:
    p = tmp / "annotations.json"
    p.write_text(json.dumps(doc))
    return p


def test_missing_and_malformed_files(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="does not exist"):
        load_coco(tmp_path / "nope.json")
    (tmp_path / "annotations.json").write_text("{not json")
    with pytest.raises(DataError, match="not valid JSON"):
        load_coco(tmp_path)
    good = json.loads((FIX / "coco_small" / "annotations.json").read_text())
    doc = json.loads(json.dumps(good))
    del doc["images"][0]["width"]
    with pytest.raises(DataError, match=r"images\[0\] \(id 1\): missing field 'width'"):
        load_coco(_write(tmp_path, doc), FIX / "coco_small" / "images")
    doc = json.loads(json.dumps(good))
    doc["annotations"][0]["keypoints"][2] = 5
    with pytest.raises(DataError, match=r"annotations\[0\] \(id 10\): keypoints 'base' visibility"):
        load_coco(_write(tmp_path, doc), FIX / "coco_small" / "images")
    doc = json.loads(json.dumps(good))
    doc["annotations"][0]["image_id"] = 99
    with pytest.raises(DataError, match="image_id 99 is not in images"):
        load_coco(_write(tmp_path, doc), FIX / "coco_small" / "images")
    doc = json.loads(json.dumps(good))
    doc["categories"][0]["keypoints"] = ["a", "b"]
    with pytest.raises(DataError, match="keypoints must be"):
        load_coco(_write(tmp_path, doc), FIX / "coco_small" / "images")
    doc = json.loads(json.dumps(good))
    doc["annotations"][1]["turbine_loc"]["lines_uv"][0] = [[1.0, 2.0]]
    with pytest.raises(DataError, match=r"turbine_loc.lines_uv\[0\]"):
        load_coco(_write(tmp_path, doc), FIX / "coco_small" / "images")
    with pytest.raises(DataError, match="photo_0.png does not exist"):
        load_coco(_write(tmp_path, good), tmp_path)
