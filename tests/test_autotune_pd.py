"""mavquad.control.autotune_pd (Design III, spec §7) at fixed states, hand-computed.

Same fixed state as tests/test_adaptive_pd.py: e = (e_x, eV_x, e_th, e_q) = (0.4, −0.05, 0.03, 0.2),
S_x = 0.58; (e_y, eV_y, e_phi, e_p) = (0.7, −0.1, −0.02, −0.1), S_y = −0.72. Defaults (spec §10.5):
gamma = 0.01, eta = beta = 0.1.
"""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from mavquad.control.adaptive_pd import pd_gains_toml
from mavquad.control.autotune_pd import AutotunePDController, AutotunePDGains
from mavquad.control.types import Reference, State
from mavquad.frames import quaternion_from_euler
from mavquad.vehicle import THESIS_QUADROTOR as P

REF = Reference((0.5, 0.5, 0.5))


def state(pos=(0.1, -0.2, 0.3), vel=(0.05, 0.1, -0.2), euler=(0.02, -0.03, 0.01), rates=(0.1, -0.2, 0.05),
          t=0.0) -> State:
    return State(t, tuple(pos), tuple(vel), quaternion_from_euler(*euler), tuple(euler), tuple(rates))


def fresh(freeze=None, **kw) -> AutotunePDController:
    c = AutotunePDController(P, AutotunePDGains(**kw), adaptation_freeze_s=freeze)
    c.reset(state(), 0.0)
    return c


def test_control_law_is_design_ii_s():
    # (81) = (49), (90) = (54): same numbers as test_case_i_law_at_a_fixed_state.
    w = fresh().update(0.0, state(), REF)
    assert w.torque_Nm[1] == pytest.approx(0.03185573, rel=1e-12)
    assert w.torque_Nm[0] == pytest.approx(-0.02849382, rel=1e-12)
    assert w.thrust_N == pytest.approx(11.2428, rel=1e-13)


def test_second_order_adaptation_at_a_fixed_state():
    # dC(0) = 0, so (86)-(89): d2Cx_i = −(1/0.01) e_i S_x = −100 * 0.58 * (0.4, −0.05, 0.03, 0.2)
    # = (−23.2, 2.9, −1.74, −11.6); (91)-(94): −100 * (−0.72) * (0.7, −0.1, −0.02, −0.1)
    # = (50.4, −7.2, −1.44, −7.2) (C-12: e_phi in (93)).
    c = fresh()
    c.update(0.0, state(), REF)
    assert c.ddCx == pytest.approx([-23.2, 2.9, -1.74, -11.6], rel=1e-12)
    assert c.ddCy == pytest.approx([50.4, -7.2, -1.44, -7.2], rel=1e-12)
    # Euler over 0.01 s: dC = 0.01 d2C, C unchanged (it moves with the old dC = 0).
    c.update(0.01, state(t=0.01), REF)
    assert c.dCx == pytest.approx([-0.232, 0.029, -0.0174, -0.116], rel=1e-12)
    assert c.Cx == [1.0, 1.0, 1.0, 1.0]
    # Now the damping acts (C-11: eta4 on dCx4): d2Cx4 = −100 (e_q S_x + 0.1 dCx4).
    assert c.ddCx[3] == pytest.approx(-100 * (0.2 * 0.58 + 0.1 * -0.116), rel=1e-12)
    c.update(0.02, state(t=0.02), REF)
    assert c.Cx == pytest.approx([1 - 0.00232, 1 + 0.00029, 1 - 0.000174, 1 - 0.00116], rel=1e-12)


def test_damping_per_coefficient_and_gains():
    # eta as four values: eta4 = 0 -> d2Cx4 = −(1/gx4) e_q S_x only.
    c = fresh(eta=(0.1, 0.1, 0.1, 0.0), gamma_x=(0.01, 0.01, 0.01, 0.02))
    c.update(0.0, state(), REF)
    c.update(0.01, state(t=0.01), REF)
    assert c.ddCx[3] == pytest.approx(-(1 / 0.02) * 0.2 * 0.58, rel=1e-12)


def test_freeze_stops_c_and_its_rate():
    c = fresh(freeze=0.015)
    for k in range(4):
        c.update(0.01 * k, state(t=0.01 * k), REF)
    assert c.frozen() and c.dCx == [0.0] * 4 and c.ddCx == [0.0] * 4
    # Adapted over [0, 0.015] only: at 0.01 C = 1 (dC was 0), then 0.005 s with dC = 0.01 d2C(0).
    assert c.Cx == pytest.approx([1 - 0.005 * 0.232, 1 + 0.005 * 0.029, 1 - 0.005 * 0.0174, 1 - 0.005 * 0.116],
                                 rel=1e-12)
    kept = list(c.Cx)
    c.update(1.0, state(t=1.0), REF)
    assert c.Cx == kept


def test_internals_and_export():
    c = fresh(freeze=0.0)
    c.update(0.0, state(), REF)
    i = c.internals()
    assert {"Cx1", "Cy4", "Sx", "Sy", "dCx1", "dCy4"} <= set(i) and all(len(k) <= 10 for k in i)
    d = tomllib.loads(pd_gains_toml(c))
    assert d["pd"]["source"] == "autotune_pd" and d["coefficients"]["Cy"] == [-1.0, -1.0, 1.0, 1.0]
    assert AutotunePDController.name == "autotune_pd"
    assert set(AutotunePDController.interfaces) == {"direct", "rates"}


def test_batch_equals_single():
    gam = np.array([0.01, 0.03])
    cx = (np.array([1.0, 1.0]), np.array([1.0, 0.5]), np.array([0.4, 1.0]), np.array([1.0, 2.0]))
    b = AutotunePDController(P, AutotunePDGains(Cx=cx, gamma_x=gam))
    s1 = [AutotunePDController(P, AutotunePDGains(Cx=(1, 1, 0.4, 1), gamma_x=0.01)),
          AutotunePDController(P, AutotunePDGains(Cx=(1, 0.5, 1, 2), gamma_x=0.03))]
    sb = state()
    sb = sb._replace(position_m=tuple(np.full(2, v) for v in sb.position_m))
    b.reset(sb, 0.0)
    for c in s1:
        c.reset(state(), 0.0)
    ref = Reference(tuple(np.full(2, 0.5) for _ in range(3)))
    for k in range(3):
        wb = b.update(0.01 * k, sb, ref)
        for i, c in enumerate(s1):
            assert float(wb.torque_Nm[1][i]) == pytest.approx(c.update(0.01 * k, state(), REF).torque_Nm[1], rel=1e-12)
    for i, c in enumerate(s1):
        assert b.coefficients(i)["Cx"] == pytest.approx(c.coefficients()["Cx"], rel=1e-12)


@pytest.mark.parametrize("bad", [dict(gamma_x=0.0), dict(eta=-1.0), dict(C4_min=-0.1), dict(Cy=(1, 2))])
def test_invalid_gains_are_refused(bad):
    with pytest.raises(ValueError):
        AutotunePDGains(**bad)
