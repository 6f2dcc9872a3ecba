"""mavquad.frames: thesis ENU/FLU <-> MAVLink NED/FRD conversions, property-based."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mavquad import frames as F

PI = math.pi
S = math.sqrt(0.5)

angle = st.floats(-PI, PI, allow_nan=False)
pitch = st.floats(-1.5, 1.5, allow_nan=False)  # away from gimbal lock (|theta| = pi/2)
coord = st.floats(-1e3, 1e3, allow_nan=False)
rate = st.floats(-5.0, 5.0, allow_nan=False)
euler = st.tuples(angle, pitch, angle)
vec = st.tuples(coord, coord, coord)


def angdiff(a, b):
    return abs(math.remainder(a - b, 2 * PI))


def mat(r):
    return np.array(r, dtype=float)


def close(a, b, tol=1e-12):
    np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), rtol=0, atol=tol)


def same_rotation(q1, q2, tol=1e-12):
    """q and -q are one rotation."""
    q1, q2 = np.asarray(q1, float), np.asarray(q2, float)
    assert min(np.max(np.abs(q1 - q2)), np.max(np.abs(q1 + q2))) <= tol, (q1, q2)


# --- round trips ----------------------------------------------------------------------

@given(vec)
def test_position_round_trip(v):
    assert F.position_ned_to_enu(*F.position_enu_to_ned(*v)) == v
    assert F.velocity_ned_to_enu(*F.velocity_enu_to_ned(*v)) == v
    assert F.position_enu_to_ned(*v) == (v[1], v[0], -v[2])


@given(vec)
def test_body_round_trip(v):
    assert F.body_frd_to_flu(*F.body_flu_to_frd(*v)) == v
    assert F.body_rates_frd_to_flu(*F.body_rates_flu_to_frd(*v)) == v
    assert F.body_rates_flu_to_frd(*v) == (v[0], -v[1], -v[2])


@given(euler)
def test_quaternion_round_trip(e):
    q = F.quaternion_from_euler(*e)
    m = F.quaternion_enu_flu_to_ned_frd(*q)
    close(F.quaternion_ned_frd_to_enu_flu(*m), q, 1e-15)  # exact inverse, sign included
    close(np.linalg.norm(m), 1.0, 1e-15)
    close(F.quaternion_enu_flu_to_ned_frd(*F.quaternion_ned_frd_to_enu_flu(*q)), q, 1e-15)


@given(euler)
def test_euler_round_trip_mavlink(e):
    back = F.euler_mavlink_to_thesis(*F.euler_thesis_to_mavlink(*e))
    assert back[0] == e[0] and back[1] == e[1]
    assert angdiff(back[2], e[2]) < 1e-15
    assert -PI < back[2] <= PI


@given(euler)
def test_euler_quaternion_round_trip_thesis(e):
    back = F.euler_from_quaternion(*F.quaternion_from_euler(*e))
    close(back[:2], e[:2], 1e-9)
    assert angdiff(back[2], e[2]) < 1e-9


# --- the closed forms against their definitions ---------------------------------------

@given(euler)
def test_quaternion_closed_form_is_the_product(e):
    q = F.quaternion_from_euler(*e)
    q_ned_enu, q_flu_frd = (0.0, S, S, 0.0), (0.0, 1.0, 0.0, 0.0)
    prod = F.quaternion_multiply(F.quaternion_multiply(q_ned_enu, q), q_flu_frd)
    same_rotation(F.quaternion_enu_flu_to_ned_frd(*q), prod, 1e-15)


@given(vec)
def test_frame_quaternions_match_vector_maps(v):
    close(F.quaternion_rotate(0.0, S, S, 0.0, *v), F.position_enu_to_ned(*v), 1e-12)
    close(F.quaternion_rotate(0.0, 1.0, 0.0, 0.0, *v), F.body_flu_to_frd(*v), 1e-12)


@given(euler, vec)
def test_rotating_body_vector_commutes_with_frame_change(e, v):
    q = F.quaternion_from_euler(*e)
    world_ned = F.position_enu_to_ned(*F.quaternion_rotate(*q, *v))
    m = F.quaternion_enu_flu_to_ned_frd(*q)
    close(F.quaternion_rotate(*m, *F.body_flu_to_frd(*v)), world_ned, 1e-9)


@given(st.tuples(angle, st.floats(-PI / 2, PI / 2), angle))
def test_mavlink_euler_relation_against_quaternion_path(e):
    """roll = phi, pitch = -theta, yaw = pi/2 - psi: checked as rotation matrices, so exact
    also at the gimbal lock where the angles are not unique."""
    mav = F.euler_thesis_to_mavlink(*e)
    m = F.quaternion_enu_flu_to_ned_frd(*F.quaternion_from_euler(*e))
    # MAVLink Euler -> quaternion uses the same ZYX formula, now in NED/FRD.
    close(mat(F.rotation_matrix_from_euler(*mav)), mat(F.rotation_matrix_from_quaternion(*m)), 1e-12)
    same_rotation(F.quaternion_from_euler(*mav), m, 1e-12)
    assert -PI < mav[2] <= PI


@given(euler)
def test_mavlink_euler_angles_from_quaternion(e):
    mav = F.euler_thesis_to_mavlink(*e)
    got = F.euler_from_quaternion(*F.quaternion_enu_flu_to_ned_frd(*F.quaternion_from_euler(*e)))
    assert angdiff(got[0], mav[0]) < 1e-9 and abs(got[1] - mav[1]) < 1e-9 and angdiff(got[2], mav[2]) < 1e-9


@given(euler)
def test_rotation_matrix_euler_equals_quaternion(e):
    close(mat(F.rotation_matrix_from_euler(*e)), mat(F.rotation_matrix_from_quaternion(*F.quaternion_from_euler(*e))), 1e-12)


# --- hand-checked attitudes -----------------------------------------------------------

def test_level_facing_east():
    assert F.euler_thesis_to_mavlink(0.0, 0.0, 0.0) == (0.0, 0.0, PI / 2)
    close(F.quaternion_enu_flu_to_ned_frd(1.0, 0.0, 0.0, 0.0), (S, 0.0, 0.0, S), 1e-16)


def test_level_facing_north_is_mavlink_identity():
    close(F.euler_thesis_to_mavlink(0.0, 0.0, PI / 2), (0.0, 0.0, 0.0), 1e-16)
    close(F.quaternion_enu_flu_to_ned_frd(*F.quaternion_from_euler(0.0, 0.0, PI / 2)), (1, 0, 0, 0), 1e-15)


def test_facing_west_and_south():
    close(F.euler_thesis_to_mavlink(0.0, 0.0, PI)[2], -PI / 2, 1e-15)
    assert F.euler_thesis_to_mavlink(0.0, 0.0, -PI / 2)[2] == PI  # (-pi, pi]: pi, not -pi


def test_nose_down_is_negative_mavlink_pitch():
    e = (0.0, 0.3, PI / 2)  # facing north, thesis theta > 0 tips x_B towards -z_W
    q = F.quaternion_from_euler(*e)
    nose = F.quaternion_rotate(*q, 1.0, 0.0, 0.0)
    close(nose, (0.0, math.cos(0.3), -math.sin(0.3)), 1e-15)
    close(F.euler_thesis_to_mavlink(*e), (0.0, -0.3, 0.0), 1e-15)
    m = F.quaternion_enu_flu_to_ned_frd(*q)
    close(F.quaternion_rotate(*m, 1.0, 0.0, 0.0), (math.cos(0.3), 0.0, math.sin(0.3)), 1e-15)  # NED: d > 0


def test_roll_right_is_positive_both_sides():
    e = (0.2, 0.0, PI / 2)  # facing north, left arm goes up
    q = F.quaternion_from_euler(*e)
    assert F.quaternion_rotate(*q, 0.0, 1.0, 0.0)[2] > 0  # y_B (left) up in ENU
    roll, pitch_, yaw = F.euler_thesis_to_mavlink(*e)
    assert roll == 0.2 and yaw == 0.0
    m = F.quaternion_enu_flu_to_ned_frd(*q)
    close(F.quaternion_rotate(*m, 0.0, 1.0, 0.0), (0.0, math.cos(0.2), math.sin(0.2)), 1e-15)  # right arm down


def test_yaw_rate_sign():
    # Thesis r > 0 turns left (counter-clockwise from above) = MAVLink yawspeed < 0.
    assert F.body_rates_flu_to_frd(0.0, 0.0, 1.0) == (0.0, -0.0, -1.0)


# --- eq (6) ---------------------------------------------------------------------------

@given(euler, st.tuples(rate, rate, rate))
def test_eq6_inverse_pair(e, w):
    phi, theta, _ = e
    rates = F.euler_rates_from_body_rates(phi, theta, *w)
    close(F.body_rates_from_euler_rates(phi, theta, *rates), w, 1e-9)


@settings(max_examples=200)
@given(st.tuples(angle, st.floats(-1.4, 1.4), angle), st.tuples(rate, rate, rate))
def test_eq6_against_finite_difference_of_rotation(e, w):
    """omega_hat = R^T Rdot for Rdot from a central difference along the Euler rates of eq (6)."""
    phi, theta, psi = e
    ed = np.array(F.euler_rates_from_body_rates(phi, theta, *w))
    h = 1e-6
    e0 = np.array(e)
    rdot = (mat(F.rotation_matrix_from_euler(*(e0 + h * ed))) - mat(F.rotation_matrix_from_euler(*(e0 - h * ed)))) / (2 * h)
    om = mat(F.rotation_matrix_from_euler(*e)).T @ rdot
    close(om, -om.T, 1e-6)
    close((om[2, 1], om[0, 2], om[1, 0]), w, 1e-6)


# --- helpers --------------------------------------------------------------------------

@given(euler, st.floats(0.01, 100.0))
def test_normalize(e, k):
    q = F.quaternion_from_euler(*e)
    close(F.quaternion_normalize(*(k * c for c in q)), q, 1e-14)


@pytest.mark.parametrize("q", [(0.0, 0.0, 0.0, 0.0), (1e-7, 0.0, 0.0, 0.0), (math.nan, 0.0, 0.0, 1.0),
                               (math.inf, 0.0, 0.0, 0.0)])
def test_normalize_rejects(q):
    assert F.quaternion_normalize(*q) is None
    arr = F.quaternion_normalize(*(np.array([c, 2.0 if i == 0 else 0.0]) for i, c in enumerate(q)))
    assert all(np.isnan(c[0]) for c in arr)
    close([c[1] for c in arr], (1, 0, 0, 0), 0)


@given(euler, euler)
def test_multiply_conjugate(a, b):
    qa, qb = F.quaternion_from_euler(*a), F.quaternion_from_euler(*b)
    close(F.quaternion_multiply(qa, F.quaternion_conjugate(*qa)), (1, 0, 0, 0), 1e-15)
    ra, rb = mat(F.rotation_matrix_from_quaternion(*qa)), mat(F.rotation_matrix_from_quaternion(*qb))
    close(mat(F.rotation_matrix_from_quaternion(*F.quaternion_multiply(qa, qb))), ra @ rb, 1e-14)


# --- arrays give the float results elementwise ----------------------------------------

RNG = np.random.default_rng(7)
N = 257
E = (RNG.uniform(-PI, PI, N), RNG.uniform(-1.5, 1.5, N), RNG.uniform(-PI, PI, N))
Q = F.quaternion_from_euler(*(float(x) for x in (0.1, 0.2, 0.3)))
QA = F.quaternion_from_euler(*E)
V = tuple(RNG.uniform(-10, 10, N) for _ in range(3))
CASES = [
    ("quaternion_from_euler", E),
    ("euler_from_quaternion", QA),
    ("rotation_matrix_from_euler", E),
    ("rotation_matrix_from_quaternion", QA),
    ("euler_rates_from_body_rates", E[:2] + V),
    ("body_rates_from_euler_rates", E[:2] + V),
    ("position_enu_to_ned", V), ("position_ned_to_enu", V),
    ("velocity_enu_to_ned", V), ("velocity_ned_to_enu", V),
    ("body_flu_to_frd", V), ("body_frd_to_flu", V),
    ("body_rates_flu_to_frd", V), ("body_rates_frd_to_flu", V),
    ("quaternion_enu_flu_to_ned_frd", QA), ("quaternion_ned_frd_to_enu_flu", QA),
    ("quaternion_conjugate", QA), ("quaternion_normalize", tuple(2.0 * c for c in QA)),
    ("quaternion_rotate", QA + V),
    ("euler_thesis_to_mavlink", E), ("euler_mavlink_to_thesis", E),
]


@pytest.mark.parametrize("name,args", CASES, ids=[c[0] for c in CASES])
def test_array_matches_float(name, args):
    fn = getattr(F, name)
    arr = np.asarray(fn(*args), dtype=float)
    flt = np.array([fn(*(float(a[i]) for a in args)) for i in range(N)], dtype=float)
    flt = np.moveaxis(flt, 0, -1)
    assert arr.shape == flt.shape
    if name in ("euler_thesis_to_mavlink", "euler_mavlink_to_thesis"):
        # A yaw at the wrap boundary may land on either end: compare yaw modulo 2 pi.
        assert np.all(np.abs(np.remainder(arr[2] - flt[2] + PI, 2 * PI) - PI) <= 2e-15)
        assert np.all((-PI < arr[2]) & (arr[2] <= PI))
        arr, flt = arr[:2], flt[:2]
    np.testing.assert_allclose(arr, flt, rtol=1e-15, atol=2e-15)


def test_quaternion_multiply_arrays():
    qb = F.quaternion_from_euler(*E)
    arr = np.array(F.quaternion_multiply(Q, qb))
    flt = np.array([F.quaternion_multiply(Q, tuple(float(c[i]) for c in qb)) for i in range(N)]).T
    np.testing.assert_allclose(arr, flt, rtol=1e-15, atol=2e-15)
