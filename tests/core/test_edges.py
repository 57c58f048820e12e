"""Edge refinement of line correspondences on synthetic images with a known silhouette."""

from __future__ import annotations

import numpy as np
import pytest

from companion.core.camera import CameraIntrinsics
from companion.core.edges import EdgeConfig, body_width_range_m, prepare_gray, refine_lines
from companion.core.frames import Pose
from companion.core.search import Correspondences
from companion.core.skeleton import TurbineModel
from companion.errors import ValidationError

CAM = CameraIntrinsics(640, 480, 320.0, 320.0, 319.5, 239.5)
CAM_HM = CAM.scaled(320, 240)
ON = EdgeConfig(enabled=True)
DEPTH_M = 32.0
WIDTH_M = 4.0  # 40 px at 32 m with f = 320 px
ROWS = np.arange(100.0, 400.0, 20.0)  # full-resolution rows of the samples


def _band_image(left: int = 300, right: int = 340, shifted_rows: slice | None = None, shift: int = 0) -> np.ndarray:
    """Dark background, a bright vertical body over columns [left, right): its middle is (left+right-1)/2."""
    img = np.full((480, 640, 3), 60, np.uint8)
    img[:, left:right] = 200
    if shifted_rows is not None:
        img[shifted_rows] = 60
        img[shifted_rows, left + shift : right + shift] = 200
    return img


def _corr(u_full: float, rows: np.ndarray = ROWS) -> Correspondences:
    """Tower samples measured at column ``u_full`` (full resolution), search normal along +u."""
    uv_full = np.stack([np.full(len(rows), u_full), rows], axis=1)
    uv_hm = (uv_full + 0.5) / 2.0 - 0.5
    xyz = np.stack(
        [(uv_full[:, 0] - CAM.cx_px) / CAM.fx_px * DEPTH_M, (rows - CAM.cy_px) / CAM.fy_px * DEPTH_M],
        axis=1,
    )
    world = np.concatenate([xyz, np.full((len(rows), 1), DEPTH_M)], axis=1)  # camera = world frame
    n = len(rows)
    e2 = np.zeros((0, 2))
    return Correspondences(
        np.zeros(0, np.int64), np.zeros((0, 3)), e2, e2, np.zeros(0),
        np.zeros(n, np.int64), world, uv_hm.copy(), uv_hm.copy(), np.tile([1.0, 0.0], (n, 1)), np.ones(n),
    )  # fmt: skip


def _refine(img: np.ndarray, corr: Correspondences, width_m: float = WIDTH_M, config: EdgeConfig = ON):
    widths = np.full((corr.n_lines, 2), width_m)
    return refine_lines(prepare_gray(img, config), CAM, CAM_HM, corr, Pose.identity(), widths, config)


def _full_u(corr: Correspondences) -> np.ndarray:
    return (np.asarray(corr.line_uv_px)[:, 0] + 0.5) * 2.0 - 0.5


def test_offset_samples_move_to_the_silhouette_middle():
    img = _band_image()  # middle at u = 319.5
    out, moved = _refine(img, _corr(322.5))  # the network 3 px right of it
    assert moved.all()
    np.testing.assert_allclose(_full_u(out), 319.5, atol=0.15)
    # rows and normals untouched: the move is along the search normal only
    np.testing.assert_allclose(np.asarray(out.line_uv_px)[:, 1], (ROWS + 0.5) / 2.0 - 0.5)


def test_disabled_is_the_identity():
    corr = _corr(322.5)
    out, moved = _refine(_band_image(), corr, config=EdgeConfig(enabled=False))
    assert not moved.any() and out is corr


def test_no_contrast_keeps_the_network_position():
    corr = _corr(322.5)
    out, moved = _refine(np.full((480, 640, 3), 90, np.uint8), corr)
    assert not moved.any()
    np.testing.assert_array_equal(out.line_uv_px, corr.line_uv_px)


def test_a_silhouette_of_the_wrong_width_is_not_the_body():
    # expected 2 m = 20 px (+-30 %), the image shows 40 px: not this body at this depth
    out, moved = _refine(_band_image(), _corr(322.5), width_m=2.0)
    assert not moved.any()


def test_a_silhouette_beyond_the_margin_is_not_taken():
    out, moved = _refine(_band_image(), _corr(319.5 + 12.0))  # 12 px off, margin 4 px
    assert not moved.any()


def test_samples_disagreeing_with_their_line_keep_the_network_position():
    # rows 280-340 show the body 3 px further right (say, an occluding body): those samples are outliers
    img = _band_image(shifted_rows=slice(280, 341), shift=3)
    corr = _corr(321.0)
    out, moved = _refine(img, corr)
    odd = (ROWS >= 280) & (ROWS <= 340)
    assert moved[~odd].all() and not moved[odd].any()
    np.testing.assert_allclose(_full_u(out)[~odd], 319.5, atol=0.15)
    np.testing.assert_allclose(_full_u(out)[odd], 321.0)


def test_too_few_agreeing_samples_refine_nothing():
    out, moved = _refine(_band_image(), _corr(322.5, rows=ROWS[:3]))  # min_line_samples 4
    assert not moved.any()


def test_image_size_must_match_the_camera():
    with pytest.raises(ValidationError, match="edge refinement: image is 320x240"):
        refine_lines(
            np.zeros((240, 320), np.float32), CAM, CAM_HM, _corr(320.0), Pose.identity(), np.full((15, 2), 4.0), ON
        )


def test_body_widths_follow_the_turbine_description():
    model = TurbineModel()
    a = model.appearance
    pts = model.skeleton().points_ned_m
    base, top, hub, tip = pts[0], pts[1], pts[2], pts[3]
    world = np.stack([base, 0.5 * (base + top), top, hub, 0.5 * (hub + tip), 0.5 * (top + hub)])
    li = np.array([0, 0, 0, 2, 2, 1])
    w = body_width_range_m(a, pts, li, world)
    np.testing.assert_allclose(w[0], a.tower_base_diameter_m)
    np.testing.assert_allclose(w[1], 0.5 * (a.tower_base_diameter_m + a.tower_top_diameter_m))
    np.testing.assert_allclose(w[2], a.tower_top_diameter_m)
    np.testing.assert_allclose(w[3], [0.15 * a.blade_root_chord_m, a.blade_root_chord_m])
    mid_chord = 0.5 * (a.blade_root_chord_m + a.blade_tip_chord_m)
    np.testing.assert_allclose(w[4], [0.15 * mid_chord, mid_chord])
    assert np.isnan(w[5]).all()  # the tower-top-to-hub line runs through the nacelle: not refined


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"margin_px": 0.0}, "edges margin_px must be within"),
        ({"min_width_px": 50.0, "max_width_px": 20.0}, "max_width_px"),
        ({"step_px": float("nan")}, "edges config"),
        ({"min_line_samples": 0}, "edges min_line_samples"),
    ],
)
def test_config_errors_name_the_key(kwargs: dict[str, float], match: str):
    with pytest.raises(ValidationError, match=match):
        EdgeConfig(**kwargs)  # type: ignore[arg-type]


def test_samples_where_another_body_could_be_seen_are_ambiguous():
    from companion.core.edges import ambiguous_samples, body_max_width_m

    # camera frame = world: x right, y down, z forward. A tower 30 m ahead, the blade pointing down hangs
    # 2 m in front of it and ends 10 m above the tower base.
    pts = np.array(
        [
            [0.0, 10.0, 30.0],  # base
            [0.0, -10.0, 30.0],  # top
            [0.0, -11.0, 28.0],  # hub
            [-15.0, -25.0, 28.0],  # tip 1, up left
            [0.3, 0.0, 28.0],  # tip 2, down in front of the tower
            [15.0, -25.0, 28.0],  # tip 3, up right
        ]
    )
    samples = np.array([[0.0, 8.0, 30.0], [0.0, -5.0, 30.0], [0.0, -9.8, 30.0], [-9.0, -19.4, 28.0]])
    li = np.array([0, 0, 0, 2])
    amb = ambiguous_samples(CAM, Pose.identity(), pts, li, samples, body_max_width_m(TurbineModel().appearance), 4.0)
    # the lower tower is clear; behind the blade and at the tower top (nacelle joint) it is not;
    # the middle of the up-left blade is clear of everything
    np.testing.assert_array_equal(amb, [False, True, True, False])
