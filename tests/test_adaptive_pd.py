"""mavquad.control.adaptive_pd (Design II, spec §6) at fixed states, hand-computed.

Thesis vehicle: m = 1.08 kg, g = 9.81, Ixx = Iyy = 0.0311, Izz = 0.0622. The fixed state
used below (thesis frame, errors = desired − actual, waypoint (0.5, 0.5, 0.5), psi_des = 0):

    position (0.1, −0.2, 0.3), velocity (0.05, 0.1, −0.2), (phi, theta, psi) = (0.02, −0.03, 0.01),
    (p, q, r) = (0.1, −0.2, 0.05)
    => e_x = 0.4, eV_x = −0.05, e_th = 0.03, e_q = 0.2; e_y = 0.7, eV_y = −0.1, e_phi = −0.02,
       e_p = −0.1; e_z = 0.2, eV_z = 0.2; e_psi = −0.01, e_r = −0.05.
"""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from mavquad.control.adaptive_pd import (AdaptivePDController, AdaptivePDGains, pd_gains_from_coefficients,
                                         pd_gains_toml, write_pd_gains_toml)
from mavquad.control.types import AttitudeTarget, Reference, State
from mavquad.frames import euler_from_quaternion, quaternion_from_euler
from mavquad.vehicle import THESIS_QUADROTOR as P

REF = Reference((0.5, 0.5, 0.5))


def state(pos=(0.1, -0.2, 0.3), vel=(0.05, 0.1, -0.2), euler=(0.02, -0.03, 0.01), rates=(0.1, -0.2, 0.05),
          t=0.0) -> State:
    return State(t, tuple(pos), tuple(vel), quaternion_from_euler(*euler), tuple(euler), tuple(rates))


def fresh(**kw) -> AdaptivePDController:
    freeze = kw.pop("adaptation_freeze_s", None)
    c = AdaptivePDController(P, AdaptivePDGains(**kw), adaptation_freeze_s=freeze)
    c.reset(state(), 0.0)
    return c


def test_case_i_law_at_a_fixed_state():
    # Cx = (1,1,1,1): S_x = 0.4 − 0.05 + 0.03 + 0.2 = 0.58; deV_x/dt = g e_th = 0.2943;
    # (49) U3 = Iyy (eV_x + deV_x/dt + e_q + S_x) = 0.0311 (−0.05 + 0.2943 + 0.2 + 0.58) = 0.03185573.
    # Cy = (−1,−1,1,1): S_y = −0.7 + 0.1 − 0.02 − 0.1 = −0.72; deV_y/dt = −g e_phi = 0.1962;
    # (54) U2 = Ixx (−eV_y − deV_y/dt + e_p + S_y) = 0.0311 (0.1 − 0.1962 − 0.1 − 0.72) = −0.02849382.
    # (42) U1 = m (g + eV_z + S_z) = 1.08 (9.81 + 0.2 + 0.4) = 11.2428; (43) U4 = Izz (e_r + S_psi)
    # = 0.0622 (−0.05 − 0.06) = −0.006842.
    c = fresh()
    w = c.update(0.0, state(), REF)
    assert w.torque_Nm[1] == pytest.approx(0.03185573, rel=1e-12)
    assert w.torque_Nm[0] == pytest.approx(-0.02849382, rel=1e-12)
    assert w.thrust_N == pytest.approx(11.2428, rel=1e-13)
    assert w.torque_Nm[2] == pytest.approx(-0.006842, rel=1e-12)
    i = c.internals()
    assert i["Sx"] == pytest.approx(0.58, rel=1e-13) and i["Sy"] == pytest.approx(-0.72, rel=1e-13)
    assert i["Sz"] == pytest.approx(0.4, rel=1e-13) and i["Spsi"] == pytest.approx(-0.06, rel=1e-12)


def test_law_is_the_pd_of_a4():
    # (49) equals the PD (32) with the gains (A4) of the same coefficients, at any state.
    C = (1.3, 0.7, 1.1, 0.8)
    Cy = (-1.2, -0.6, 0.9, 1.4)
    c = fresh(Cx=C, Cy=Cy, Kx=1.5, Ky=0.7)
    w = c.update(0.0, state(), REF)
    k = pd_gains_from_coefficients(P, C, Cy, Kx=1.5, Ky=0.7)
    assert w.torque_Nm[1] == pytest.approx(k["kp_x"] * 0.4 + k["kd_x"] * -0.05 + k["kp_theta"] * 0.03
                                           + k["kd_theta"] * 0.2, rel=1e-12)
    assert w.torque_Nm[0] == pytest.approx(k["kp_y"] * 0.7 + k["kd_y"] * -0.1 + k["kp_phi"] * -0.02
                                           + k["kd_phi"] * -0.1, rel=1e-12)


def test_pd_gains_of_case_i_match_spec_section_8():
    # Spec §8: Case I (kp_x, kd_x, kp_th, kd_th) = (0.0311, 0.0622, 0.336, 0.0622); y the same
    # magnitudes with the y-position gains negative. z: kp = m = 1.08, kd = 2 m = 2.16.
    k = pd_gains_from_coefficients(P, (1, 1, 1, 1), (-1, -1, 1, 1))
    assert (k["kp_x"], k["kd_x"], k["kd_theta"]) == pytest.approx((0.0311, 0.0622, 0.0622), rel=1e-12)
    assert k["kp_theta"] == pytest.approx(0.0311 * 10.81, rel=1e-12)  # 0.336191
    assert (k["kp_y"], k["kd_y"], k["kp_phi"], k["kd_phi"]) == pytest.approx((-0.0311, -0.0622, 0.336191, 0.0622),
                                                                             rel=1e-12)
    assert (k["kp_z"], k["kd_z"], k["thrust_ff_N"]) == pytest.approx((1.08, 2.16, 10.5948), rel=1e-12)


def test_adaptation_rates_safe_and_exact():
    # (50)-(53) with gamma = 0.1 at S_x = 0.58: exact 1/S = 1.7241379; (A5) S/(S^2 + 1e-4) = 1.7236256.
    # de/dt = (eV_x, deV_x/dt, e_q, −U3/Iyy) = (−0.05, 0.2943, 0.2, −1.02430).
    # exact: dC = −0.1 de/S = (0.0086207, −0.0507414, −0.0344828, 0.1766034).
    c = fresh(regularisation="exact")
    c.update(0.0, state(), REF)
    assert c.dCx == pytest.approx([0.008620689655172414, -0.05074137931034482, -0.034482758620689655,
                                   0.17660344827586208], rel=1e-10)
    c = fresh()
    c.update(0.0, state(), REF)
    assert c.dCx == pytest.approx([0.00861812778603269, -0.05072630014858841, -0.03447251114413076,
                                   0.1765509658246657], rel=1e-10)
    # y, S_y = −0.72: dCy = −0.1 (eV_y, deV_y/dt, e_p, −U2/Ixx) S/(S^2 + eps^2).
    assert c.dCy == pytest.approx([-0.013886210221793639, 0.027244744455159117, -0.013886210221793639,
                                   0.1272254580520733], rel=1e-10)


def test_rate_clip_and_c4_floor():
    # gamma = 100: |dC| = 1000x the values above (8.6, 50.7, 34.5, 176.6) > 2: all clip to ±2 (A6).
    c = fresh(gamma_x=100.0, gamma_y=100.0)
    c.update(0.0, state(), REF)
    assert c.dCx == [2.0, -2.0, -2.0, 2.0]
    # (A7): Cx4 = 0.01 is used as 0.05; Cx4 = −0.01 as −0.05; exact mode divides by 0.01.
    for c4, used in ((0.01, 0.05), (-0.01, -0.05), (0.0, 0.05), (0.3, 0.3)):
        assert fresh().c4_used(c4) == used
    num = 1.0 * -0.05 + 1.0 * 0.2943 + 1.0 * 0.2 + 1.0 * (0.4 - 0.05 + 0.03 + 0.01 * 0.2)
    w = fresh(Cx=(1, 1, 1, 0.01)).update(0.0, state(), REF)
    assert w.torque_Nm[1] == pytest.approx(P.Iyy_kg_m2 * num / 0.05, rel=1e-12)
    w = fresh(Cx=(1, 1, 1, 0.01), regularisation="exact").update(0.0, state(), REF)
    assert w.torque_Nm[1] == pytest.approx(P.Iyy_kg_m2 * num / 0.01, rel=1e-12)


def test_exact_law_at_s_zero_gives_inf_not_an_exception():
    # On the waypoint at rest S_x = 0: exact (50) is 0/0 -> NaN (floats, as numpy would).
    c = fresh(regularisation="exact")
    c.update(0.0, state((0.5, 0.5, 0.5), (0, 0, 0), (0, 0, 0), (0, 0, 0)), REF)
    assert all(math.isnan(v) for v in c.dCx)
    c = fresh()  # safe: S/(S^2 + eps^2) = 0
    c.update(0.0, state((0.5, 0.5, 0.5), (0, 0, 0), (0, 0, 0), (0, 0, 0)), REF)
    assert c.dCx == [0.0, 0.0, 0.0, 0.0]


def test_euler_integration_and_freeze():
    # C(t) = C(t_prev) + dt dC/dt(t_prev): after a second update 0.01 s later, Cx = 1 + 0.01 dCx.
    c = fresh()
    c.update(0.0, state(), REF)
    d = list(c.dCx)
    c.update(0.01, state(t=0.01), REF)
    assert c.Cx == pytest.approx([1.0 + 0.01 * v for v in d], rel=1e-14)
    # Freeze at 0.005 s: only 0.005 s of adaptation, then C constant and dC = 0.
    c = fresh(adaptation_freeze_s=0.005)
    c.update(0.0, state(), REF)
    c.update(0.01, state(t=0.01), REF)
    assert c.Cx == pytest.approx([1.0 + 0.005 * v for v in d], rel=1e-14)
    assert c.dCx == [0.0] * 4 and c.frozen()
    frozen = list(c.Cx)
    c.update(0.02, state(t=0.02), REF)
    assert c.Cx == frozen
    # adaptation_freeze_s = 0: the fixed-coefficient PD.
    c = fresh(adaptation_freeze_s=0.0)
    for k in range(5):
        c.update(0.01 * k, state(t=0.01 * k), REF)
    assert c.Cx == [1.0] * 4 and c.Cy == [-1.0, -1.0, 1.0, 1.0]


def test_internals_names_fit_named_value_float():
    i = fresh().internals()
    assert {"Cx1", "Cx4", "Cy1", "Cy4", "Sx", "Sy", "Sz", "Spsi", "dCx1", "dCy4"} <= set(i)
    assert all(len(k) <= 10 and k.isascii() for k in i)
    assert all(isinstance(v, float) for v in i.values())


def test_rates_interface_is_the_same_law():
    c1, c2 = fresh(), fresh()
    w = c1.update(0.0, state(), REF)
    tgt = c2.position_loop(0.0, state(), REF)
    assert isinstance(tgt, AttitudeTarget) and tgt.thrust_N == w.thrust_N
    assert euler_from_quaternion(*tgt.attitude_q) == pytest.approx((0.0, 0.0, 0.0), abs=1e-15)  # (27)
    assert c2.attitude_loop(0.0, state(), tgt).torque_Nm == w.torque_Nm
    assert c2.dCx == c1.dCx
    with pytest.raises(RuntimeError, match="position_loop"):
        c2.attitude_loop(0.5, state(t=0.5), tgt)
    assert "attitude" not in AdaptivePDController.interfaces
    assert set(AdaptivePDController.interfaces) == {"direct", "rates"}


def test_heading_frame_is_identity_at_zero_and_rotates_otherwise():
    # psi_des = pi/2: the world +y error is the heading frame's +x error.
    c = fresh()
    s = state((0.0, 0.0, 0.0), (0, 0, 0), (0, 0, math.pi / 2), (0, 0, 0))
    c.update(0.0, s, Reference((0.0, 0.3, 0.0), yaw_rad=math.pi / 2))
    assert c.Sx == pytest.approx(0.3, abs=1e-12) and c.Sy == pytest.approx(0.0, abs=1e-12)


def test_batch_equals_single_vehicles():
    rng = np.random.default_rng(3)
    sets = [((1, 1, 1, 1), (-1, -1, 1, 1)), ((1, 0.5, 1, 2), (-2, -1, 0.3, 1)), ((1.2, 1.7, 1.1, 0.35), (-1, -2, 1, .5))]
    Cx = tuple(np.array([s[0][i] for s in sets], float) for i in range(4))
    Cy = tuple(np.array([s[1][i] for s in sets], float) for i in range(4))
    gam = np.array([0.1, 0.03, 0.3])
    batch = AdaptivePDController(P, AdaptivePDGains(Cx=Cx, Cy=Cy, gamma_x=gam, gamma_y=gam))
    singles = [AdaptivePDController(P, AdaptivePDGains(Cx=s[0], Cy=s[1], gamma_x=g, gamma_y=g))
               for s, g in zip(sets, gam)]
    pos = rng.normal(0, 0.3, (5, 3, 3))
    st = [State(0.0, tuple(np.array(pos[k, :, j]) for j in range(3)), tuple(0.2 * pos[k, :, j] for j in range(3)),
                (1.0, 0.0, 0.0, 0.0), tuple(0.05 * pos[k, :, j] for j in range(3)),
                tuple(0.1 * pos[k, :, j] for j in range(3))) for k in range(5)]
    batch.reset(st[0], 0.0)
    for c in singles:
        c.reset(state(), 0.0)
    ref = Reference((np.full(3, 0.5), np.full(3, 0.5), np.full(3, 0.5)))
    for k in range(5):
        wb = batch.update(0.01 * k, st[k], ref)
        for i, c in enumerate(singles):
            si = State(0.0, *(tuple(float(v[i]) for v in f) for f in st[k][1:3]), (1.0, 0.0, 0.0, 0.0),
                       *(tuple(float(v[i]) for v in f) for f in st[k][4:6]))
            ws = c.update(0.01 * k, si, REF)
            assert float(wb.torque_Nm[1][i]) == pytest.approx(ws.torque_Nm[1], rel=1e-12, abs=1e-15)
            assert float(wb.torque_Nm[0][i]) == pytest.approx(ws.torque_Nm[0], rel=1e-12, abs=1e-15)
    for i, c in enumerate(singles):
        assert batch.coefficients(i)["Cx"] == pytest.approx(c.coefficients()["Cx"], rel=1e-12)
    with pytest.raises(ValueError, match="index"):
        batch.coefficients()


def test_pd_gain_export_toml(tmp_path):
    c = fresh(adaptation_freeze_s=0.0)
    c.update(0.0, state(), REF)
    text = pd_gains_toml(c)
    d = tomllib.loads(text)
    assert d["pd"]["source"] == "adaptive_pd" and d["pd"]["adaptation_frozen"] is True
    assert d["pd"]["kp_x"] == pytest.approx(0.0311, rel=1e-12)
    assert d["pd"]["kp_y"] == pytest.approx(-0.0311, rel=1e-12)
    assert d["coefficients"]["Cx"] == [1.0, 1.0, 1.0, 1.0]
    assert d["stability"]["hurwitz_x"] is False  # Case I is marginal (spec §8)
    path = write_pd_gains_toml(c, tmp_path / "gains.toml")
    assert tomllib.loads(path.read_text()) == d


@pytest.mark.parametrize("bad", [dict(Cx=(1, 1, 1)), dict(gamma_x=-0.1), dict(regularisation="magic"),
                                 dict(eps_S=0.0), dict(Kx=0.0), dict(Cz=(1.0, 0.0)), dict(Cdot_max=0.0)])
def test_invalid_gains_are_refused(bad):
    with pytest.raises(ValueError):
        AdaptivePDGains(**bad)
