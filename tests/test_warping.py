"""stabcli.compensation.warping with known answers: the soft limit, the bounds, the crop zoom, the warp."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stabcli.compensation.warping import (
    Bounds,
    bound_correction,
    chroma_matrix,
    crop_zoom,
    output_matrix,
    soft_limit,
    warp_plane,
    warp_yuv420,
)
from stabcli.config import CompensationConfig
from stabcli.geometry import Similarity, apply_points, image_centre, invert_similarity, similarity_matrix

# --- soft_limit -------------------------------------------------------------------------------------------------


def test_soft_limit_is_the_identity_up_to_the_knee() -> None:
    for v in np.linspace(-0.6, 0.6, 25):
        assert soft_limit(float(v), 1.0, 0.6) == float(v)  # exactly
    assert soft_limit(3.0, 10.0, 0.3) == 3.0


def test_soft_limit_known_values() -> None:
    # Beyond the knee k = 0.6: k + (1 - k) tanh((|v| - k) / (1 - k)), odd.
    assert soft_limit(0.8, 1.0, 0.6) == pytest.approx(0.6 + 0.4 * math.tanh(0.5), rel=1e-15)
    assert soft_limit(-0.8, 1.0, 0.6) == pytest.approx(-(0.6 + 0.4 * math.tanh(0.5)), rel=1e-15)
    assert soft_limit(25.0, 10.0, 0.5) == pytest.approx(5.0 + 5.0 * math.tanh(4.0), rel=1e-15)
    # knee 0: a pure tanh of the bound.
    assert soft_limit(0.3, 2.0, 0.0) == pytest.approx(2.0 * math.tanh(0.15), rel=1e-15)
    assert soft_limit(1e6, 1.0, 0.6) == 1.0 and soft_limit(-1e6, 1.0, 0.6) == -1.0


def test_soft_limit_never_exceeds_the_bound_and_is_monotone_and_smooth() -> None:
    bound, knee = 2.0, 0.6
    v = np.linspace(-10, 10, 4001)
    out = np.array([soft_limit(float(x), bound, knee) for x in v])
    assert np.all(np.abs(out) <= bound)
    assert np.all(np.diff(out) >= 0)
    np.testing.assert_allclose(out, -out[::-1], atol=1e-15)  # odd
    # Continuous first derivative at the knee: slope 1 on both sides.
    k, h = knee * bound, 1e-6
    assert (soft_limit(k + h, bound, knee) - soft_limit(k, bound, knee)) / h == pytest.approx(1.0, abs=1e-5)
    assert (soft_limit(k, bound, knee) - soft_limit(k - h, bound, knee)) / h == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize("bound", [0.0, -1.0])
def test_soft_limit_with_no_budget_is_zero(bound: float) -> None:
    assert soft_limit(0.5, bound, 0.6) == 0.0 and soft_limit(-3.0, bound, 0.0) == 0.0


# --- Bounds and bound_correction ---------------------------------------------------------------------------------


def test_bounds_from_config() -> None:
    b = Bounds.from_config(CompensationConfig(), 640, 360)
    assert (b.shift_x_px, b.shift_y_px) == pytest.approx((25.6, 14.4))
    assert b.angle_rad == pytest.approx(math.radians(1.5)) and b.log_scale == pytest.approx(math.log(1.02))
    assert b.knee == 0.6
    b = Bounds.from_config(CompensationConfig(max_shift_px=10.0, max_rotation_deg=0.0, max_zoom=0.0, knee=0.2), 640, 360)
    assert (b.shift_x_px, b.shift_y_px, b.angle_rad, b.log_scale, b.knee) == (10.0, 10.0, 0.0, 0.0, 0.2)


BOUNDS = Bounds(shift_x_px=20.0, shift_y_px=10.0, angle_rad=0.02, log_scale=0.03, knee=0.5)


def test_a_correction_within_the_knee_passes_unchanged() -> None:
    corr = Similarity(0.01, -0.015, -10.0, 5.0)  # each exactly at knee * bound
    out, limited = bound_correction(corr, BOUNDS)
    assert out == corr and limited is False


@pytest.mark.parametrize("field", ["angle_rad", "log_scale", "tx_px", "ty_px"])
def test_one_parameter_beyond_the_knee_is_limited_alone(field: str) -> None:
    bound = {"angle_rad": 0.02, "log_scale": 0.03, "tx_px": 20.0, "ty_px": 10.0}[field]
    values = {"angle_rad": 0.001, "log_scale": -0.002, "tx_px": 3.0, "ty_px": -4.0}
    values[field] = -3.0 * bound
    out, limited = bound_correction(Similarity(**values), BOUNDS)
    assert limited is True
    for name, v in values.items():
        expected = -(0.5 * bound + 0.5 * bound * math.tanh(2.5 / 0.5)) if name == field else v
        assert getattr(out, name) == pytest.approx(expected, rel=1e-14), name
    assert abs(getattr(out, field)) < bound


@pytest.mark.parametrize("field", ["angle_rad", "log_scale", "tx_px", "ty_px"])
def test_between_the_knee_and_the_bound_is_limited(field: str) -> None:
    bound = {"angle_rad": 0.02, "log_scale": 0.03, "tx_px": 20.0, "ty_px": 10.0}[field]
    out, limited = bound_correction(Similarity(**{field: 0.75 * bound}), BOUNDS)
    assert limited is True
    assert getattr(out, field) == pytest.approx(0.5 * bound + 0.5 * bound * math.tanh(0.5), rel=1e-14)
    out, limited = bound_correction(Similarity(**{field: 0.5 * bound}), BOUNDS)
    assert limited is False and getattr(out, field) == 0.5 * bound


def test_bounded_corrections_stay_inside_the_budget() -> None:
    rng = np.random.default_rng(0)
    for _ in range(200):
        corr = Similarity(*(rng.normal(0, 5, 4) * [0.02, 0.03, 20.0, 10.0]))
        out, limited = bound_correction(corr, BOUNDS)
        assert abs(out.angle_rad) <= 0.02 and abs(out.log_scale) <= 0.03
        assert abs(out.tx_px) <= 20.0 and abs(out.ty_px) <= 10.0
        assert limited == (out != corr)


# --- crop_zoom --------------------------------------------------------------------------------------------------


def _corners(w: int, h: int) -> np.ndarray:
    return np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], dtype=np.float64)


def _overshoot(corr: Similarity, w: int, h: int, zoom: float) -> float:
    """How far (px) outside the input the output's corners come from (<= 0: no border shows).

    An output pixel p shows the input at ``A^{-1} p`` with ``A = output_matrix``; the
    input covers ``[-0.5, w - 0.5] x [-0.5, h - 0.5]``.
    """
    src = apply_points(invert_similarity(output_matrix(corr, w, h, zoom)), _corners(w, h))
    return float(max((-0.5 - src[:, 0]).max(), (src[:, 0] - (w - 0.5)).max(),
                     (-0.5 - src[:, 1]).max(), (src[:, 1] - (h - 0.5)).max()))


def test_crop_zoom_without_a_budget_is_one() -> None:
    assert crop_zoom(Bounds(0.0, 0.0, 0.0, 0.0, 0.6), 640, 360) == 1.0
    # Half a pixel of slack: shifts up to 0.5 px hide no border.
    assert crop_zoom(Bounds(0.5, 0.5, 0.0, 0.0, 0.6), 640, 360) == 1.0


@pytest.mark.parametrize(("w", "h", "sx", "sy"), [(640, 360, 25.6, 14.4), (320, 240, 5.0, 30.0), (101, 57, 0.0, 3.0)])
def test_crop_zoom_for_shifts_only_is_the_analytic_value(w: int, h: int, sx: float, sy: float) -> None:
    # The view's half-size (n - 1) / 2 / zoom plus the shift must stay within n / 2.
    expected = max((w - 1) / (w - 2 * sx), (h - 1) / (h - 2 * sy), 1.0)
    assert crop_zoom(Bounds(sx, sy, 0.0, 0.0, 0.6), w, h) == pytest.approx(expected, rel=1e-9)


@pytest.mark.parametrize("ls", [0.01, math.log(1.1)])
def test_crop_zoom_for_scale_only_is_the_analytic_value(ls: float) -> None:
    w, h = 640, 360
    expected = math.exp(ls) * max((w - 1) / w, (h - 1) / h)
    assert crop_zoom(Bounds(0.0, 0.0, 0.0, ls, 0.6), w, h) == pytest.approx(expected, rel=1e-9)


def test_crop_zoom_for_rotation_only_is_the_analytic_value() -> None:
    # A corner (x, y) of the half-size rotated by a: x cos a + y sin a <= W / 2 (and the same for y).
    w, h, a = 640, 360, math.radians(3.0)
    hx, hy = (w - 1) / 2, (h - 1) / 2
    expected = max((hx * math.cos(a) + hy * math.sin(a)) / (w / 2), (hy * math.cos(a) + hx * math.sin(a)) / (h / 2))
    assert crop_zoom(Bounds(0.0, 0.0, a, 0.0, 0.6), w, h) == pytest.approx(expected, rel=1e-9)


CASES = [
    (Bounds.from_config(CompensationConfig(), 640, 360), 640, 360),
    (Bounds.from_config(CompensationConfig(margin=0.1, max_rotation_deg=5.0, max_zoom=0.1), 320, 240), 320, 240),
    (Bounds.from_config(CompensationConfig(margin=0.0, max_rotation_deg=20.0, max_zoom=0.0), 400, 100), 400, 100),
    (Bounds.from_config(CompensationConfig(max_shift_px=12.0, max_rotation_deg=2.0, max_zoom=0.05, knee=0.0), 192, 108),
     192, 108),
    # A large rotation with a one-sided shift, where the worst angle lies strictly inside the
    # range: crop_zoom checks 9 angles and misses it (a 0.12 px border). No CompensationConfig
    # gives such bounds today (its shift bounds are proportional to the frame or equal in px).
    pytest.param(Bounds(50.0, 0.0, 0.5, 0.0, 0.6), 200, 200,
                 marks=pytest.mark.xfail(strict=True, reason="latent: crop_zoom's 9-angle grid misses the worst angle")),
]


@pytest.mark.parametrize(("bounds", "w", "h"), CASES)
def test_crop_zoom_hides_every_border_for_all_corrections_within_the_budget(bounds: Bounds, w: int, h: int) -> None:
    zoom = crop_zoom(bounds, w, h)
    assert 1.0 < zoom < 4.0
    limits = np.array([bounds.angle_rad, bounds.log_scale, bounds.shift_x_px, bounds.shift_y_px])
    rng = np.random.default_rng(1)
    # Random corrections inside the box, the box's corners with random angles, and
    # arbitrary corrections after bound_correction (which keeps them in the budget).
    inside = rng.uniform(-1, 1, (300, 4)) * limits
    extreme = rng.choice([-1.0, 1.0], (300, 4)) * limits
    extreme[:, 0] = rng.uniform(-1, 1, 300) * limits[0]
    wild = [bound_correction(Similarity(*(rng.normal(0, 3, 4) * limits)), bounds)[0].as_array() for _ in range(100)]
    worst = max(_overshoot(Similarity(*c), w, h, zoom) for c in [*inside, *extreme, *wild])
    assert worst <= 1e-3  # a thousandth of a pixel: no visible border
    # ... and it is the smallest such zoom: 0.1 % less shows a border for some extreme correction.
    grid = [Similarity(a, s * limits[1], x * limits[2], y * limits[3])
            for a in np.linspace(-limits[0], limits[0], 61) for s in (-1, 1) for x in (-1, 1) for y in (-1, 1)]
    assert max(_overshoot(c, w, h, zoom * 0.999) for c in grid) > 0


# --- output_matrix ----------------------------------------------------------------------------------------------


def test_output_matrix_without_zoom_is_the_correction_about_the_centre() -> None:
    corr = Similarity(0.1, 0.05, 3.0, -2.0)
    np.testing.assert_array_equal(output_matrix(corr, 640, 360, 1.0), similarity_matrix(corr, (319.5, 179.5)))


def test_output_matrix_known_points() -> None:
    w, h, zoom = 640, 360, 1.25
    c = np.array(image_centre(w, h))
    corr = Similarity(math.radians(90.0), math.log(2.0), 3.0, -2.0)
    m = output_matrix(corr, w, h, zoom)
    # The centre moves by zoom * t; a point d from the centre goes to
    # c + zoom * (2 R(90) d + t), with R(90) (x, y) = (-y, x) (clockwise on screen, y down).
    got = apply_points(m, np.array([c, c + [10.0, 0.0], c + [0.0, 4.0]]))
    expected = np.array([c + [3.75, -2.5], c + 1.25 * np.array([3.0, 18.0]), c + 1.25 * np.array([-5.0, -2.0])])
    np.testing.assert_allclose(got, expected, atol=1e-9)
    # Zoom only: a pure scaling about the centre.
    np.testing.assert_allclose(output_matrix(Similarity(), w, h, 2.0)[:2], [[2, 0, -c[0]], [0, 2, -c[1]]], atol=1e-12)


# --- warping ----------------------------------------------------------------------------------------------------


def _texture(h: int, w: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(20, 236, (h, w), dtype=np.uint8)


def _yuv(w: int = 64, h: int = 48) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return _texture(h, w, 1), _texture(h // 2, w // 2, 2), _texture(h // 2, w // 2, 3)


def test_warp_yuv420_integer_shift_moves_every_plane_and_fills_black() -> None:
    y, u, v = _yuv()
    m = output_matrix(Similarity(0.0, 0.0, 4.0, -2.0), 64, 48, 1.0)  # content right 4, up 2
    oy, ou, ov = warp_yuv420((y, u, v), m, "black")
    assert oy.shape == y.shape and ou.shape == u.shape and oy.dtype == np.uint8
    # dst(p) = src(p - t): luma by (4, -2), chroma (half size) by (2, -1).
    np.testing.assert_array_equal(oy[:46, 4:], y[2:, :60])
    np.testing.assert_array_equal(ou[:23, 2:], u[1:, :30])
    np.testing.assert_array_equal(ov[:23, 2:], v[1:, :30])
    # Uncovered: black in YUV (Y 16, U = V 128).
    assert np.all(oy[:, :4] == 16) and np.all(oy[46:, :] == 16)
    assert np.all(ou[:, :2] == 128) and np.all(ov[23:, :] == 128)


def test_warp_yuv420_replicate_border_repeats_the_edge() -> None:
    y, u, v = _yuv()
    oy, ou, _ = warp_yuv420((y, u, v), output_matrix(Similarity(0.0, 0.0, 4.0, 0.0), 64, 48, 1.0), "replicate")
    np.testing.assert_array_equal(oy[:, :4], np.repeat(y[:, :1], 4, axis=1))
    np.testing.assert_array_equal(ou[:, :2], np.repeat(u[:, :1], 2, axis=1))


def test_warp_yuv420_odd_shift_interpolates_chroma_by_half_a_pixel() -> None:
    y, u, v = _yuv()
    oy, ou, _ = warp_yuv420((y, u, v), output_matrix(Similarity(0.0, 0.0, 3.0, 0.0), 64, 48, 1.0), "black")
    np.testing.assert_array_equal(oy[:, 3:], y[:, :61])
    mean = (u[:, :-2].astype(int) + u[:, 1:-1].astype(int)) / 2  # chroma x - 1.5: between x - 2 and x - 1
    assert np.abs(ou[:, 2:].astype(int) - mean).max() <= 1


def test_warp_plane_identity_and_known_rotation() -> None:
    y = _texture(48, 64, 4)
    np.testing.assert_array_equal(warp_plane(y, np.eye(3), "black"), y)
    # 180 degrees about the centre of an image flips both axes exactly.
    m = output_matrix(Similarity(math.pi, 0.0, 0.0, 0.0), 64, 48, 1.0)
    np.testing.assert_array_equal(warp_plane(y, m, "black"), y[::-1, ::-1])


def test_chroma_matrix_known_answers() -> None:
    np.testing.assert_allclose(chroma_matrix(np.eye(3)), np.eye(3), atol=1e-15)
    shift = similarity_matrix(Similarity(0.0, 0.0, 6.0, -3.0), (0.0, 0.0))
    np.testing.assert_allclose(chroma_matrix(shift)[:2, 2], [3.0, -1.5], atol=1e-12)
    # A rotation and zoom about the luma centre keeps the chroma centre fixed.
    w, h = 64, 48
    m = output_matrix(Similarity(0.3, 0.1, 0.0, 0.0), w, h, 1.1)
    cc = np.array([image_centre(w // 2, h // 2)])
    np.testing.assert_allclose(apply_points(chroma_matrix(m), cc), cc, atol=1e-12)
    np.testing.assert_allclose(chroma_matrix(m)[:2, :2], m[:2, :2], atol=1e-15)


@pytest.mark.parametrize("interpolation", ["cubic", "lanczos"])
def test_a_sharper_interpolation_keeps_more_detail_at_a_sub_pixel_shift(interpolation: str) -> None:
    """Bilinear averages neighbours at a half-pixel shift (the sharpness the issue measured); cubic and Lanczos
    keep more of a fine texture's contrast."""
    from stabcli.compensation.warping import warp_plane

    rng = np.random.default_rng(0)
    plane = rng.integers(0, 256, (64, 64), dtype=np.uint8)
    shift = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])
    inner = (slice(8, -8), slice(8, -8))

    def detail(img: np.ndarray) -> float:
        return float(np.abs(np.diff(img[inner].astype(np.float64), axis=1)).mean())

    linear = warp_plane(plane, shift, "replicate", interpolation="linear")
    sharper = warp_plane(plane, shift, "replicate", interpolation=interpolation)
    assert detail(sharper) > 1.1 * detail(linear)
