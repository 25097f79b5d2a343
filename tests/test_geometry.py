"""Similarity <-> matrix round trips and the homography -> similarity construction."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from stabcli.geometry import (
    IDENTITY,
    Similarity,
    accumulate,
    apply_points,
    image_centre,
    invert_similarity,
    matrix_similarity,
    similarity_matrix,
)
from stabcli.motion.homography import similarity_from_homography

sims = st.builds(
    Similarity,
    st.floats(-3.0, 3.0),
    st.floats(-1.0, 1.0),
    st.floats(-2000, 2000),
    st.floats(-2000, 2000),
)
centres = st.tuples(st.floats(0, 2000), st.floats(0, 2000))


@given(sims, centres)
def test_matrix_round_trip(sim: Similarity, centre: tuple[float, float]) -> None:
    back = matrix_similarity(similarity_matrix(sim, centre), centre)
    assert math.isclose(back.angle_rad, sim.angle_rad, abs_tol=1e-9)
    assert math.isclose(back.log_scale, sim.log_scale, abs_tol=1e-9)
    assert math.isclose(back.tx_px, sim.tx_px, abs_tol=1e-6)
    assert math.isclose(back.ty_px, sim.ty_px, abs_tol=1e-6)


@given(sims, centres)
def test_inverse_composes_to_identity(sim: Similarity, centre: tuple[float, float]) -> None:
    m = similarity_matrix(sim, centre)
    np.testing.assert_allclose(invert_similarity(m) @ m, np.eye(3), atol=1e-8)


def test_translation_is_centre_displacement() -> None:
    c = image_centre(641, 361)
    assert c == (320.0, 180.0)
    m = similarity_matrix(Similarity(0.3, 0.1, 5.0, -7.0), c)
    np.testing.assert_allclose(apply_points(m, np.array([c]))[0], [325.0, 173.0])


def test_positive_angle_turns_clockwise_on_screen() -> None:
    # A point to the right of the centre moves down (y grows) for a positive angle.
    c = (0.0, 0.0)
    p = apply_points(similarity_matrix(Similarity(math.radians(10), 0, 0, 0), c), np.array([[10.0, 0.0]]))[0]
    assert p[1] > 0


def test_accumulate_constant_path_stays_constant() -> None:
    steps = np.stack([np.eye(3)] * 5)
    np.testing.assert_allclose(accumulate(steps), steps)


def test_accumulate_translations_add() -> None:
    c = (50.0, 40.0)
    step = similarity_matrix(Similarity(0, 0, 2.0, 1.0), c)
    acc = accumulate(np.stack([np.eye(3), step, step, step]))
    last = matrix_similarity(acc[-1], c)
    assert math.isclose(last.tx_px, 6.0) and math.isclose(last.ty_px, 3.0)


@given(sims.filter(lambda s: abs(s.angle_rad) < 1.0 and abs(s.log_scale) < 0.5))
def test_similarity_from_exact_similarity_homography(sim: Similarity) -> None:
    w, h = 640, 360
    hmat = similarity_matrix(sim, image_centre(w, h))
    got = similarity_from_homography(hmat, w, h)
    assert math.isclose(got.angle_rad, sim.angle_rad, abs_tol=1e-9)
    assert math.isclose(got.log_scale, sim.log_scale, abs_tol=1e-9)
    assert math.isclose(got.tx_px, sim.tx_px, abs_tol=1e-6)
    assert math.isclose(got.ty_px, sim.ty_px, abs_tol=1e-6)


def test_similarity_from_projective_homography_uses_mean_angle() -> None:
    # An affine with two different angle estimates: the result is their mean.
    w, h = 400, 300
    a1, a2 = math.radians(2.0), math.radians(4.0)
    lin = np.array([[math.cos(a1), -math.sin(a2)], [math.sin(a1), math.cos(a2)]])
    m = np.eye(3)
    m[:2, :2] = lin
    got = similarity_from_homography(m, w, h)
    assert math.isclose(math.degrees(got.angle_rad), 3.0, abs_tol=1e-6)


def test_identity() -> None:
    assert IDENTITY.as_array().tolist() == [0.0, 0.0, 0.0, 0.0]
    assert Similarity.from_array(np.array([1.0, 2.0, 3.0, 4.0])) == Similarity(1.0, 2.0, 3.0, 4.0)
