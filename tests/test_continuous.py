"""Continuous-time integration (studies/continuous.py): the controller at every RK4 stage, its
states integrated with the plant, cross-checked against scipy's DOP853 at tight tolerances on
the same right-hand side (issue 15: "continuous RK4 at 1 ms within 1 mm of it over 60 s")."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.integrate import DOP853, solve_ivp

from mavquad.cli import main
from mavquad.control.types import Reference
from mavquad.mission import INTEGRATIONS as MISSION_INTEGRATIONS, load_mission, parse_mission
from studies.continuous import ClosedLoop
from studies.direct import INTEGRATIONS, fly, scenario_from_mission, state_for_controller
from sitl.world.physics import hover_state
from studies.reproduce import MISSIONS_DIR

RTOL, ATOL = 1e-9, 1e-11  # DOP853 "tight": far below the 1 mm being checked


def _ivp_setup(mission_name: str, **gains):
    """The mission's continuous closed loop as an ODE y' = f(t, y), y = (13 plant states, controller
    states); ``gains``: fields of the mission's gains to override."""
    from dataclasses import replace

    mission = load_mission(MISSIONS_DIR / mission_name)
    if gains:
        c = mission.controller
        mission = replace(mission, controller=replace(c, gains=replace(c.gains, **gains)))
    scenario, ctrl = scenario_from_mission(mission, integration="continuous")
    params = scenario.params
    s0 = list(hover_state(params))
    needs_acc = "acceleration" in ctrl.telemetry_needs
    ctrl.reset(state_for_controller(0.0, s0, params if needs_acc else None), 0.0)
    loop = ClosedLoop(ctrl, params, scenario.wind, scenario.saturate, needs_acc)
    ref = Reference(tuple(mission.waypoints[0].position_m))
    loop.rhs(0.0, s0[:13], ctrl.internal_state(), ref)  # the law's first call (as the runner's first step)
    y0 = np.array(s0[:13] + list(ctrl.internal_state()))

    def f(t, y):
        ds, dx, _, _ = loop.rhs(t, list(y[:13]), tuple(y[13:]), ref)
        return np.array(list(ds) + list(dx))

    return mission, scenario, y0, f


def _rk4_positions(mission, scenario, t_end: float):
    """Continuous RK4 at 1 ms (``studies.direct.fly``), positions every 10 ms up to ``t_end``."""
    from dataclasses import replace

    _, ctrl = scenario_from_mission(mission, integration="continuous")
    res = fly(ctrl, replace(scenario, duration_s=t_end, record_every=10))
    return res, np.asarray(res.record.t_s), np.asarray(res.record.position_m)


def test_integration_names_agree():
    assert tuple(MISSION_INTEGRATIONS) == tuple(INTEGRATIONS) == ("sampled", "continuous")


def test_d1_ii_continuous_rk4_within_1_mm_of_dop853_over_60_s():
    """D1-II (HOSMC, Case II wind, the mission's gains): the whole 60 s."""
    mission, scenario, y0, f = _ivp_setup("hosmc_wind_case2.toml")
    res, t, pos = _rk4_positions(mission, scenario, 60.0)
    assert not res.diverged
    sol = solve_ivp(f, (0.0, 60.0), y0, method="DOP853", rtol=RTOL, atol=ATOL, t_eval=t)
    assert sol.status == 0, sol.message
    err = np.abs(sol.y[:3].T - pos).max()
    print(f"D1-II: continuous RK4 at 1 ms vs DOP853, max position difference {err * 1e3:.3e} mm")
    assert err < 1e-3, f"continuous RK4 at 1 ms is {err * 1e3:.3f} mm from DOP853"


def test_d2_i_continuous_rk4_within_1_mm_of_dop853_until_the_c4_singularity():
    """D2-I (Design II, Case I, spec §10.4): RK4 at 1 ms agrees with DOP853 to < 1 mm as long
    as the ODE has a solution. It stops having one: the adaptation drives Cy4 to exactly 0 at
    t = 5.33 s, where the (A7) floor sign(C4) max(|C4|, C4_min) jumps from +C4_min to -C4_min
    (and U2 with it), and DOP853 stalls there. What a fixed-step integrator does after that is
    decided by its step size (docs/design2_3.md)."""
    mission, scenario, y0, f = _ivp_setup("adaptive_pd_case1.toml")
    res, t, pos = _rk4_positions(mission, scenario, 5.0)
    sol = solve_ivp(f, (0.0, 5.0), y0, method="DOP853", rtol=RTOL, atol=ATOL, t_eval=t)
    assert sol.status == 0, sol.message
    err = np.abs(sol.y[:3].T - pos).max()
    print(f"D2-I: continuous RK4 at 1 ms vs DOP853 over 0-5 s, max position difference {err * 1e3:.3e} mm")
    assert err < 1e-3, f"continuous RK4 at 1 ms is {err * 1e3:.3f} mm from DOP853 over 0-5 s"
    # Past 5 s: DOP853 gets stuck at Cy4 = 0 (steps of ~1e-8 s) before 5.4 s.
    solver = DOP853(f, 5.0, sol.y[:, -1], 8.0, rtol=1e-7, atol=1e-9)
    for _ in range(3000):
        solver.step()
        if solver.status != "running":
            break
    assert solver.status == "running" and 5.25 < solver.t < 5.4
    assert solver.step_size < 1e-6
    cy4 = solver.y[13 + 7]
    print(f"D2-I: DOP853 stuck at t = {solver.t:.4f} s (step {solver.step_size:.1e} s), Cy4 = {cy4:.2e}, "
          f"Cx4 = {solver.y[13 + 3]:.4f}")
    assert abs(cy4) < 1e-3, f"Cy4 = {cy4}"


def test_d2_i_with_the_c4_projection_continuous_rk4_within_1_mm_of_dop853_over_60_s():
    """D2-I with (A7)'s C4 projection (dC4/dt := 0 while |C4| <= C4_min and pointing toward 0),
    the well-posed form of the law (docs/design2_3.md): C4 cannot reach the jump of the floor,
    the ODE has a solution for the whole 60 s, and RK4 at 1 ms follows DOP853 to < 1 mm over
    all of it (measured 2026-12-17: 0.035 mm, largest at 6.3 s), to the converged set."""
    mission, scenario, y0, f = _ivp_setup("adaptive_pd_case1.toml", C4_projection=True)
    res, t, pos = _rk4_positions(mission, scenario, 60.0)
    assert not res.diverged
    sol = solve_ivp(f, (0.0, 60.0), y0, method="DOP853", rtol=RTOL, atol=ATOL, t_eval=t)
    assert sol.status == 0, sol.message
    err = np.abs(sol.y[:3].T - pos).max()
    print(f"D2-I with the C4 projection: continuous RK4 at 1 ms vs DOP853 over 60 s, max position "
          f"difference {err * 1e3:.3e} mm")
    assert err < 1e-3, f"continuous RK4 at 1 ms is {err * 1e3:.3f} mm from DOP853"
    assert np.abs(sol.y[:3, -1] - np.asarray(mission.waypoints[0].position_m)).max() < 1e-3  # converged


def test_continuous_runs_do_not_depend_on_the_control_rate_and_match_the_sampled_physics():
    """No adaptation (D2-I-0): continuous and sampled at 1 kHz differ only by the sampling (< 5 mm
    over 20 s of the marginal Case I oscillation); the control rate is ignored in continuous mode."""
    from dataclasses import replace

    mission = load_mission(MISSIONS_DIR / "adaptive_pd_case1_fixed.toml")
    out = {}
    for how in ("sampled", "continuous"):
        sc, c = scenario_from_mission(mission, integration=how)
        out[how] = fly(c, replace(sc, duration_s=20.0)).record
    assert out["continuous"].meta["integration"] == "continuous"
    d = np.abs(out["continuous"].position_m - out["sampled"].position_m).max()
    assert 0 < d < 5e-3
    slow = replace(mission, controller=replace(mission.controller, rate_hz=50.0))
    sc, c = scenario_from_mission(slow, integration="continuous")
    rec = fly(c, replace(sc, duration_s=20.0)).record
    assert np.array_equal(rec.position_m, out["continuous"].position_m)


def test_mission_key_and_cli(tmp_path, capsys):
    text = (MISSIONS_DIR / "adaptive_pd_case1_fixed.toml").read_text()
    text = text.replace('[sitl]\nwind = "none"', '[sitl]\nwind = "none"\nintegration = "continuous"')
    path = tmp_path / "m.toml"
    path.write_text(text)
    m = load_mission(path)
    assert m.sitl.integration == "continuous"
    assert any("sitl.integration: ignored" in n for n in m.notices_for_sitl())
    with pytest.raises(ValueError, match="integration"):
        parse_mission(text.replace('integration = "continuous"', 'integration = "exact"'))
    code = main(["sim", "--mission", str(path), "--duration", "2", "--json"])
    assert code == 0
    assert json.loads(capsys.readouterr().out)["integration"] == "continuous"
    code = main(["sim", "--mission", str(path), "--duration", "2", "--json", "--integration", "sampled"])
    assert code == 0
    assert json.loads(capsys.readouterr().out)["integration"] == "sampled"
    # Bad combinations: a clear error, exit 2.
    assert main(["sim", "--integration", "continuous", "--control-rate", "250", "--duration", "1"]) == 2
    assert "--control-rate" in capsys.readouterr().err
    assert main(["sim", "--integration", "continuous", "--ground", "--duration", "1"]) == 2
    assert "ground" in capsys.readouterr().err


def test_batch_continuous_matches_single_flights():
    from dataclasses import replace

    from mavquad.control.autotune_pd import AutotunePDController, AutotunePDGains
    from studies.direct import Scenario, Waypoint, fly_batch

    Cx = (np.array([1.0, 1.0]), np.array([1.0, 1.0]), np.array([1.0, 0.4]), np.array([1.0, 1.0]))
    Cy = (np.array([-1.0, -2.0]), np.array([-1.0, -0.5]), np.array([1.0, 1.0]), np.array([1.0, 1.0]))
    sc = Scenario(waypoints=(Waypoint((1.0, 1.0, 1.0)),), duration_s=3.0, integration="continuous")
    from mavquad.vehicle import THESIS_QUADROTOR

    batch = fly_batch(AutotunePDController(THESIS_QUADROTOR, AutotunePDGains(Cx=Cx, Cy=Cy)),
                      np.ones((2, 3)), sc)
    for i in range(2):
        g = AutotunePDGains(Cx=tuple(float(c[i]) for c in Cx), Cy=tuple(float(c[i]) for c in Cy))
        one = fly(AutotunePDController(THESIS_QUADROTOR, g), sc)
        assert np.allclose(np.asarray(batch.final_state)[:13, i], one.final_state[:13], rtol=0, atol=1e-9)
