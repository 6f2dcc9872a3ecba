"""Spec §9 scenario checks of Designs II and III (D2-*, D3-*), flown with studies.direct.fly.

Thesis conditions (spec §9): hover start at the origin, step waypoint, ideal actuators, no
ground, RK4 physics at dt = 1 ms with the controller at 1 kHz (zero-order hold between calls).
Gains: spec §10.4 / §10.5 unless a test says otherwise. Findings and numbers:
docs/design2_3.md. D2-I with the §10.4 defaults, D2-II, D2-III and D2-IV do not reproduce;
their tests assert the measured behaviour, each with the reason in a comment.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavquad.control.adaptive_pd import AdaptivePDController, AdaptivePDGains
from mavquad.control.autotune_pd import AutotunePDController, AutotunePDGains
from mavquad.control.stability import coefficients_stable
from mavquad.metrics import flight_metrics
from mavquad.vehicle import THESIS_QUADROTOR as P
from studies.direct import Scenario, Waypoint, fly

WP2 = (Waypoint((0.5, 0.5, 0.5)),)
WP3 = (Waypoint((1.0, 1.0, 1.0)),)
D2_CASES = {"I": ((1, 1, 1, 1), (-1, -1, 1, 1)), "II": ((1, 0.5, 1, 2), (-2, -1, 0.3, 1)),
            "III": ((1, -0.5, 1, 3), (1, -1, 0.3, 1))}
D3_CASES = {"1": ((1, 1, 1, 1), (-1, -1, 1, 1)), "2": ((1, 1, 0.4, 1), (-2, -0.5, 1, 1)),
            "3": ((1, 0.5, 1, 2), (-2, -1, 1, 3))}


class Logged:
    """A controller wrapper that samples ``internals()`` every 0.1 s (the tlog's job in a flight)."""

    def __init__(self, inner) -> None:
        self.inner, self.name, self.interfaces = inner, inner.name, inner.interfaces
        self.telemetry_needs = inner.telemetry_needs
        self.t, self.rows = [], []

    def reset(self, state, t):
        self.inner.reset(state, t)

    def update(self, t, state, ref):
        w = self.inner.update(t, state, ref)
        if round(t * 1000) % 100 == 0:
            self.t.append(t)
            self.rows.append(dict(self.inner.internals()))
        return w

    def series(self, key):
        return np.array(self.t), np.array([r[key] for r in self.rows])


class Flight:
    def __init__(self, ctrl, waypoints, duration_s, dt_s=1e-3):
        self.log = Logged(ctrl)
        self.ctrl = ctrl
        self.result = fly(self.log, Scenario(waypoints=waypoints, duration_s=duration_s, dt_s=dt_s,
                                             record_every=10))
        rec = self.result.record
        self.t = rec.t_s
        self.err = rec.position_m - rec.reference_position_m
        self.rec = rec

    def amplitude(self, t0, t1):
        """max |e_i| per axis over t0 <= t <= t1."""
        m = (self.t >= t0) & (self.t <= t1)
        return np.abs(self.err[m]).max(axis=0)

    def error_at(self, t):
        return float(np.linalg.norm(self.err[np.argmin(np.abs(self.t - t))]))

    @property
    def diverged_at(self):
        return self.rec.t_s[-1] if self.result.diverged else None

    def stable(self):
        c = self.ctrl.coefficients()
        ok, margin = coefficients_stable(c["Cx"], c["Cy"])
        return bool(ok), float(margin)


def design2(case, freeze=None, **kw):
    cx, cy = D2_CASES[case]
    return AdaptivePDController(P, AdaptivePDGains(Cx=cx, Cy=cy, **kw), adaptation_freeze_s=freeze)


def design3(case, freeze=None, **kw):
    cx, cy = D3_CASES[case]
    return AutotunePDController(P, AutotunePDGains(Cx=cx, Cy=cy, **kw), adaptation_freeze_s=freeze)


# ------------------------------------------------------------------------------ Design II

@pytest.fixture(scope="module")
def d2_i_0():
    return Flight(design2("I", freeze=0.0), WP2, 60.0)


def test_d2_i_0_oscillates_for_a_long_time(d2_i_0):
    # Thesis: "oscillates for a long time". Case I is marginal (spec §8): ±5 cm at 0.5 m, sustained.
    f = d2_i_0
    assert not f.result.diverged
    amp = f.amplitude(40, 60)
    assert amp[0] > 0.01 and amp[1] > 0.01
    assert f.ctrl.Cx == [1.0] * 4 and f.ctrl.Cy == [-1.0, -1.0, 1.0, 1.0]
    assert f.stable()[0] is False


@pytest.fixture(scope="module")
def d2_i_defaults():
    return Flight(design2("I"), WP2, 60.0)


def test_d2_i_with_spec_defaults_diverges(d2_i_defaults):
    # NOT REPRODUCED with the §10.4 set (gamma = 0.1, eps_S = 0.01, Cdot_max = 2, C4_min = 0.05).
    # What happens: S is held near 0 by the adaptation (|S| ~ eps_S), so the coefficients move as
    # a gradient flow that nothing ties to stability; Cx2 and Cy2 change sign by ~5 s, the motion
    # on the (now unstable) surface grows and the vehicle flips at ~8.4 s. The spec's scratch
    # model converged with these values, but integrated the coefficients by RK4 together with the
    # plant; on the linearised subsystem that RK4 converges at dt = 1, 0.5, 0.25 and 0.0625 ms
    # (to different C) but diverges at 2 ms and at 0.125 ms, and every zero-order-hold version
    # (control at 1-10 kHz, as any real controller is) diverges: the outcome is set by the
    # discretisation, not by the law (docs/design2_3.md).
    f = d2_i_defaults
    assert f.result.diverged and 5.0 < f.diverged_at < 15.0
    assert f.stable()[0] is False  # the coefficients had left the Hurwitz region
    _, cx2 = f.log.series("Cx2")
    assert cx2.min() < 0.0  # the sign condition of §8 broken by the adaptation


D2_I_FOUND = dict(gamma_x=0.3, gamma_y=0.3, eps_S=0.03, Cdot_max=math.inf, C4_projection=True)


@pytest.fixture(scope="module")
def d2_i_found():
    return Flight(design2("I", **D2_I_FOUND), WP2, 60.0)


def test_d2_i_converges_with_the_one_setting_found(d2_i_found):
    # The only setting, of 220 Case I settings searched with fly_batch (gamma 0.003-1, eps_S
    # 0.003-0.3, Cdot_max 0.2-inf, projection on/off), for which Case I converges: the §9 check
    # passes for it.
    f = d2_i_found
    assert not f.result.diverged
    assert f.amplitude(20, 60).max() < 0.01
    ok, margin = f.stable()
    assert ok and margin > 0.1
    t, c = f.log.series("Cx2")
    assert np.ptp(c[t >= 50]) < 1e-6  # C constant at the end


def test_d2_i_found_setting_is_fragile():
    # ... and it is isolated: the same setting at dt = 0.5 ms (controller at 2 kHz) diverges (at
    # 19.4 s), and so does its neighbour eps_S = 0.025 (docs/design2_3.md). A measured fact.
    f = Flight(design2("I", **D2_I_FOUND), WP2, 30.0, dt_s=5e-4)
    assert f.result.diverged


@pytest.mark.parametrize("case", ["II", "III"])
def test_d2_unstable_sets_without_adaptation_diverge_quickly(case):
    # Thesis: "quickly spirals into instability" / "highly unstable"; §9: diverges within 10 s.
    f = Flight(design2(case, freeze=0.0), WP2, 30.0)
    assert f.result.diverged and f.diverged_at < 10.0


D2_ATTEMPTS = [dict(), dict(gamma_x=0.1, gamma_y=0.01), dict(gamma_x=0.01, gamma_y=0.01, eps_S=0.1),
               dict(D2_I_FOUND), dict(gamma_x=0.03, gamma_y=0.03, Cdot_max=0.5, C4_projection=True)]


@pytest.mark.parametrize("case", ["II", "III"])
@pytest.mark.parametrize("setting", range(len(D2_ATTEMPTS)))
def test_d2_ii_iii_adaptive_diverge(case, setting):
    # NOT REPRODUCED (thesis: converges "after some deviation" / "after a large deviation").
    # Every setting tried diverges: 380 fly_batch runs per case (search 1: gamma_x = gamma_y
    # 0.003-0.3, eps_S 0.003-0.3, Cdot_max 0.2-inf, projection on/off; search 2: gamma_x
    # 0.003-0.3, gamma_y/gamma_x 0.1-3, eps_S 0.01-0.1, Cdot_max 0.1-2, projection on) all
    # flipped, the latest at 8.9 s, most within ~1 s of the unadapted divergence (5.0 s, 4.5 s):
    # the unstable surface grows at 0.43-0.9 1/s (§8) and the adaptation, whose only aim is
    # S -> 0, does not steer C into the Hurwitz region (docs/design2_3.md).
    # A third, random search (1000 settings, the eight gamma_i per coefficient log-uniform in
    # 1e-4..1, eps_S 1e-3..0.3, Cdot_max 0.05..20, projection on) diverged 1000 of 1000, by 11 s.
    # These five stand for them: §10.4, the spec's linear-model window, weak, the D2-I setting,
    # a rate-limited one.
    f = Flight(design2(case, **D2_ATTEMPTS[setting]), WP2, 20.0)
    assert f.result.diverged and f.diverged_at < 12.0


def test_d2_iv_never_reaches_the_freeze():
    # NOT REPRODUCED: Case IV starts as Case III, which diverges (above) long before the freeze
    # at 45 s, so the frozen-PD leg to (1, 1, 1) is never flown.
    f = Flight(design2("III", freeze=45.0), (Waypoint((0.5, 0.5, 0.5)), Waypoint((1, 1, 1), start_s=45.0)), 90.0)
    assert f.result.diverged and f.diverged_at < 45.0
    assert not f.ctrl.frozen()


# ----------------------------------------------------------------------------- Design III

@pytest.fixture(scope="module")
def d3():
    out = {"1-0": Flight(design3("1", freeze=0.0), WP3, 60.0), "1": Flight(design3("1"), WP3, 60.0),
           "2-0": Flight(design3("2", freeze=0.0), WP3, 20.0), "2": Flight(design3("2"), WP3, 60.0),
           "3-0": Flight(design3("3", freeze=0.0), WP3, 20.0),
           "3": Flight(design3("3", freeze=60.0), (Waypoint((1, 1, 1)), Waypoint((2, 2, 2), start_s=60.0)), 100.0)}
    return out


def test_d3_1_0_not_settled_at_20_s(d3):
    # Thesis: "oscillates for a period of time before stabilizing" (marginal, §8): ~10 cm at 1 m.
    f = d3["1-0"]
    assert not f.result.diverged
    assert f.amplitude(20, 60)[:2].min() > 0.01


def test_d3_1_converges_to_a_hurwitz_set(d3):
    f = d3["1"]
    assert not f.result.diverged and f.error_at(60.0) < 0.02
    ok, margin = f.stable()
    assert ok and margin > 0.05
    last = f.log.rows[-1]
    assert max(abs(last[f"dC{a}{i}"]) for a in "xy" for i in range(1, 5)) < 1e-3  # dC/dt ~ 0
    # "better, faster": the 40-60 s deviation is below the unadapted one.
    assert f.amplitude(40, 60).max() < d3["1-0"].amplitude(40, 60).max()


@pytest.mark.parametrize("case", ["2-0", "3-0"])
def test_d3_unstable_sets_without_adaptation_diverge(d3, case):
    f = d3[case]
    assert f.result.diverged and f.diverged_at < 15.0


def test_d3_2_converges_to_a_hurwitz_set(d3):
    f = d3["2"]
    assert not f.result.diverged and f.error_at(60.0) < 0.02
    ok, margin = f.stable()
    assert ok and margin > 0.05


def test_d3_3_converges_then_the_frozen_pd_flies_the_second_leg(d3):
    f = d3["3"]
    assert not f.result.diverged
    assert f.error_at(59.9) < 0.02 and f.error_at(100.0) < 0.02
    assert f.ctrl.frozen()
    ok, _ = f.stable()
    assert ok
    m = flight_metrics(f.rec)
    assert m["reference_switch_time_s"] == pytest.approx(60.0, abs=0.011)
    assert m["overshoot_m"] < 0.05
