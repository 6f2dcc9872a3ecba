"""mavquad.control.stability: the closed-form analysis of spec §8, cross-checked.

The cross-checks build the linearised x–θ / y–φ closed loop two independent ways and compare
its numpy.linalg.eigvals with the closed-form poles: (1) the PD gains (A4) on the plant (44) /
(A3); (2) the gains read off the real controller by finite differences at hover.
"""

from __future__ import annotations

import numpy as np
import pytest

from mavquad.control.adaptive_pd import AdaptivePDController, AdaptivePDGains, pd_gains_from_coefficients
from mavquad.control.stability import coefficients_stable, cubic_roots, surface_stability
from mavquad.control.types import Reference, State
from mavquad.frames import quaternion_from_euler
from mavquad.vehicle import THESIS_QUADROTOR as P

G = P.g_m_s2

# Spec §8 table: (coefficients, axis, cubic roots).
SPEC_TABLE = [
    ((1, 0.5, 1, 2), "x", (-1.357, complex(0.428, 1.852), complex(0.428, -1.852))),
    ((-2, -1, 0.3, 1), "y", (-1.636, complex(0.668, 3.398), complex(0.668, -3.398))),
    ((1, -0.5, 1, 3), "x", (-1.986, complex(0.826, 0.982), complex(0.826, -0.982))),
    ((1, -1, 0.3, 1), "y", (0.901, complex(-0.6, 3.245), complex(-0.6, -3.245))),
    ((1, 1, 0.4, 1), "x", (-0.95, complex(0.275, 3.203), complex(0.275, -3.203))),
    ((-2, -0.5, 1, 1), "y", (-2.388, complex(0.694, 2.781), complex(0.694, -2.781))),
    ((-2, -1, 1, 3), "y", (-1.384, complex(0.525, 2.109), complex(0.525, -2.109))),
]


def linear_closed_loop(C, axis, K=1.0):
    """4x4 error dynamics d/dt (e, eV, e_ang, e_rate) with U = k . e (A4) on (A2)/(A3)."""
    Cx, Cy = (C, (-1, -1, 1, 1)) if axis == "x" else ((1, 1, 1, 1), C)
    k = pd_gains_from_coefficients(P, Cx, Cy, Kx=K, Ky=K)
    if axis == "x":
        gains, inertia, s = (k["kp_x"], k["kd_x"], k["kp_theta"], k["kd_theta"]), P.Iyy_kg_m2, G
    else:
        gains, inertia, s = (k["kp_y"], k["kd_y"], k["kp_phi"], k["kd_phi"]), P.Ixx_kg_m2, -G
    A = np.array([[0, 1, 0, 0], [0, 0, s, 0], [0, 0, 0, 1], [0, 0, 0, 0]], float)
    A[3] = -np.array(gains) / inertia  # de_rate/dt = -U/I
    return A


def sorted_c(z):
    z = np.asarray(z, complex).ravel()
    return z[np.lexsort((np.round(z.imag, 9), np.round(z.real, 9)))]


@pytest.mark.parametrize("C, axis, roots", SPEC_TABLE)
def test_spec_table_rows_are_unstable_with_the_listed_roots(C, axis, roots):
    s = surface_stability(C, axis)
    assert s.hurwitz is False and s.margin_1_s < 0
    assert sorted_c(s.poles[1:]) == pytest.approx(sorted_c(roots), abs=2e-3)
    assert sorted_c(s.poles) == pytest.approx(sorted_c(np.linalg.eigvals(linear_closed_loop(C, axis))), abs=1e-9)


def test_case_i_is_marginal():
    # Cx2 Cx3 = Cx1 Cx4: roots −1, ±j sqrt(g): the Routh gap is exactly 0, not Hurwitz, margin 0.
    for C, axis in (((1, 1, 1, 1), "x"), ((-1, -1, 1, 1), "y")):
        s = surface_stability(C, axis)
        assert s.hurwitz is False and s.routh_gap == 0.0
        assert s.margin_1_s == pytest.approx(0.0, abs=1e-12)
        assert sorted_c(s.poles[1:]) == pytest.approx(sorted_c([-1, 1j * G ** 0.5, -1j * G ** 0.5]), abs=1e-12)


def test_routh_conditions_in_closed_form():
    # x: all C > 0 and C2 C3 > C1 C4; (1.23, 1.71, 1.11, 0.35) (spec §12's Design II Case I end).
    s = surface_stability((1.23, 1.71, 1.11, 0.35), "x")
    assert s.hurwitz and s.routh_gap == pytest.approx(1.11 * G * 1.71 - 0.35 * G * 1.23, rel=1e-12)
    assert s.margin_1_s == pytest.approx(0.7476, abs=1e-4)  # spec §12: max Re −0.75
    # y: Cy1, Cy2 < 0 and |Cy2| Cy3 > |Cy1| Cy4.
    assert surface_stability((-0.22, -0.47, 0.99, 1.18), "y").hurwitz
    assert not surface_stability((-1.0, -0.5, 1.0, 1.0), "y").hurwitz
    # K <= 0 or C4 = 0 is never stable.
    assert not surface_stability((1.23, 1.71, 1.11, 0.35), "x", K=0.0).hurwitz
    s0 = surface_stability((1.0, 1.0, 1.0, 0.0), "x")
    assert not s0.hurwitz and s0.margin_1_s == -np.inf


def test_random_sets_agree_with_eigenvalues():
    rng = np.random.default_rng(7)
    n_checked = 0
    for _ in range(400):
        axis = "x" if rng.random() < 0.5 else "y"
        C = tuple(rng.uniform(-2, 3, 4))
        K = float(rng.uniform(0.2, 3))
        if abs(C[3]) < 0.05:
            continue
        s = surface_stability(C, axis, K)
        eig = np.linalg.eigvals(linear_closed_loop(C, axis, K))
        assert sorted_c(s.poles) == pytest.approx(sorted_c(eig), abs=1e-6 * (1 + np.abs(eig).max()))
        if abs(np.max(eig.real)) > 1e-6:
            assert s.hurwitz == bool(np.max(eig.real) < 0)
            assert s.margin_1_s == pytest.approx(-np.max(eig.real), abs=1e-6 * (1 + np.abs(eig).max()))
            n_checked += 1
    assert n_checked > 300


def test_vectorised_equals_scalar():
    Cs = [(1, 1, 1, 1), (1.23, 1.71, 1.11, 0.35), (1, -0.5, 1, 3), (0.1, 0.99, 1.0, 1.05)]
    arr = tuple(np.array([c[i] for c in Cs], float) for i in range(4))
    v = surface_stability(arr, "x")
    for i, c in enumerate(Cs):
        s = surface_stability(c, "x")
        assert v.hurwitz[i] == s.hurwitz and v.margin_1_s[i] == pytest.approx(s.margin_1_s, abs=1e-12)
    ok, m = coefficients_stable(arr, tuple(-a if i < 2 else a for i, a in enumerate(arr)))
    assert list(ok) == [False, True, False, True]


def test_cubic_roots_closed_form_triple_and_real_roots():
    assert sorted_c(cubic_roots(1, 3, 3, 1)) == pytest.approx([-1, -1, -1], abs=1e-5)  # (s + 1)^3
    assert sorted_c(cubic_roots(2, -12, 22, -12)) == pytest.approx([1, 2, 3], abs=1e-12)


def _state(x, v, ang, rate, axis):
    pos, vel, eul, rates = [0.0] * 3, [0.0] * 3, [0.0] * 3, [0.0] * 3
    i, j = (0, 1) if axis == "x" else (1, 0)  # x: theta = eul[1], q = rates[1]; y: phi, p
    pos[i], vel[i], eul[j], rates[j] = x, v, ang, rate
    return State(0.0, tuple(pos), tuple(vel), quaternion_from_euler(*eul), tuple(eul), tuple(rates))


@pytest.mark.parametrize("C, axis", [((1.23, 1.71, 1.11, 0.35), "x"), ((1, 0.5, 1, 2), "x"),
                                     ((-2, -1, 0.3, 1), "y"), ((-0.22, -0.47, 0.99, 1.18), "y")])
def test_controller_linearisation_matches_the_closed_form(C, axis):
    # The controller itself (adaptation frozen), linearised at hover on the waypoint by central
    # differences, closed around the plant (44) / (A3): its eigenvalues are the §8 poles.
    gains = AdaptivePDGains(Cx=C) if axis == "x" else AdaptivePDGains(Cy=C)
    ctrl = AdaptivePDController(P, gains, adaptation_freeze_s=0.0)
    ref = Reference((0.0, 0.0, 0.0))
    inertia = P.Iyy_kg_m2 if axis == "x" else P.Ixx_kg_m2
    tau = 1 if axis == "x" else 0
    h = 1e-6
    row = []
    for k in range(4):
        d = [0.0] * 4
        d[k] = h
        up = ctrl.update(0.0, _state(*d, axis), ref).torque_Nm[tau]
        d[k] = -h
        dn = ctrl.update(0.0, _state(*d, axis), ref).torque_Nm[tau]
        row.append((up - dn) / (2 * h) / inertia)
    s = G if axis == "x" else -G  # xddot = g theta, yddot = -g phi (M2)
    A = np.array([[0, 1, 0, 0], [0, 0, s, 0], [0, 0, 0, 1], row], float)  # state (pos, vel, ang, rate)
    eig = np.linalg.eigvals(A)
    st = surface_stability(C, axis)
    assert sorted_c(st.poles) == pytest.approx(sorted_c(eig), abs=1e-5)
    assert st.hurwitz == bool(np.max(eig.real) < 0)
