"""The compiled controller kernels (studies/compiled.py, mavquad/_jit.py) against the readable
classes on the reference loops of studies/direct.py.

The kernels run the classes' own law functions, so every comparison here is expected to be
bit-identical; the assertions allow 1e-9 m (the issue's bound) and report the largest
difference. No timing is asserted (bench/bench_sim.py measures speed).
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mavquad.control.adaptive_pd import AdaptivePDController, AdaptivePDGains
from mavquad.control.autotune_pd import AutotunePDController, AutotunePDGains
from mavquad.control.hosmc import HOSMCController, HOSMCGains
from mavquad.control.pid import PIDController
from mavquad.control.smc import SMCController, SMCGains
from mavquad.mission import load_mission
from mavquad.vehicle import THESIS_QUADROTOR
from studies import compiled, direct
from studies.direct import Scenario, Waypoint, fly, fly_batch, scenario_from_mission
from sitl.world.physics import rest_state
from sitl.world.wind import make_wind

pytestmark = pytest.mark.skipif(not direct.jit_enabled(), reason="MAVQUAD_NO_JIT=1: nothing is compiled")

ROOT = Path(__file__).resolve().parents[1]
# the missions with a direct form (not the autopilot's own position controller, which needs an autopilot)
THESIS_MISSIONS = [p for p in sorted((ROOT / "missions" / "thesis").glob("*.toml"))
                   if "direct" in load_mission(p).controller.entry.interfaces]
#: Missions with a [trajectory]: the compiled loops fly waypoints, a trajectory flies the reference loop.
TRAJECTORY_MISSIONS = [p for p in THESIS_MISSIONS if load_mission(p).trajectory is not None]
THESIS_MISSIONS = [p for p in THESIS_MISSIONS if p not in TRAJECTORY_MISSIONS]
P = THESIS_QUADROTOR
TOL_M = 1e-9


def _same_flight(ref, fast, tol=TOL_M) -> float:
    """Assert two Results are the same flight; returns the largest position difference [m]."""
    assert ref.status == fast.status and ref.reason == fast.reason
    a, b = ref.record, fast.record
    assert a.t_s.shape == b.t_s.shape
    np.testing.assert_array_equal(a.t_s, b.t_s)
    np.testing.assert_array_equal(a.reference_position_m, b.reference_position_m)
    np.testing.assert_array_equal(a.wind_force_N, b.wind_force_N)
    diff = float(np.max(np.abs(a.position_m - b.position_m))) if a.position_m.size else 0.0
    finite = np.isfinite(a.position_m)
    assert np.array_equal(finite, np.isfinite(b.position_m))
    np.testing.assert_allclose(b.position_m[finite], a.position_m[finite], rtol=0, atol=tol)
    for field in ("velocity_m_s", "euler_rad", "body_rates_rad_s", "motor_forces_N"):
        x, y = getattr(a, field), getattr(b, field)
        ok = np.isfinite(x)
        np.testing.assert_allclose(y[ok], x[ok], rtol=0, atol=1e-6, err_msg=field)
    assert a.meta == b.meta
    return diff


@pytest.mark.parametrize("path", THESIS_MISSIONS, ids=lambda p: p.stem)
def test_thesis_mission_same_flight(path):
    """Every thesis mission (spec §9 scenarios, missions/thesis/) flown direct: the compiled
    path and the reference path give the same trajectory."""
    mission = load_mission(path)
    scenario, controller = scenario_from_mission(mission)
    assert compiled.supported(controller, scenario) == ""
    ref = fly(controller, scenario, path="reference")
    scenario, controller = scenario_from_mission(mission)
    fast = fly(controller, scenario)
    assert fast.record.meta == ref.record.meta
    assert _same_flight(ref, fast) <= TOL_M


@pytest.mark.parametrize("path", TRAJECTORY_MISSIONS, ids=lambda p: p.stem)
def test_trajectory_missions_fly_the_reference_loop(path):
    """A trajectory is sampled at every control step: the compiled (waypoint) loops say why they
    cannot fly it, and the default path is the reference loop, sample for sample."""
    mission = load_mission(path)
    scenario, controller = scenario_from_mission(mission)
    assert "trajectory" in compiled.supported(controller, scenario)
    ref = fly(controller, scenario, path="reference")
    scenario, controller = scenario_from_mission(mission)
    default = fly(controller, scenario)
    assert np.array_equal(default.record.position_m, ref.record.position_m)
    assert np.array_equal(default.record.reference_position_m, ref.record.reference_position_m)


def _hosmc(signal="measured", **kw):
    return lambda tmax: HOSMCController(P, HOSMCGains(accel_signal=signal), thrust_max_N=tmax)


VARIANTS = {
    "pid": lambda tmax: PIDController(P, thrust_max_N=tmax),
    "smc": lambda tmax: SMCController(P, thrust_max_N=tmax),
    "smc_sign": lambda tmax: SMCController(P, SMCGains(eta_pos=0.0, eta_att=0.0), thrust_max_N=tmax),
    "hosmc": _hosmc(),
    "hosmc_lowpass": _hosmc("lowpass"),
    "hosmc_model": _hosmc("model"),
    "hosmc_complementary": _hosmc("complementary"),
    "adaptive_pd": lambda tmax: AdaptivePDController(P, thrust_max_N=tmax),
    "adaptive_pd_exact": lambda tmax: AdaptivePDController(P, AdaptivePDGains(regularisation="exact"),
                                                          thrust_max_N=tmax),
    "adaptive_pd_projection": lambda tmax: AdaptivePDController(
        P, AdaptivePDGains(C4_projection=True, Cx=(1.0, 0.5, 1.0, 0.06)), thrust_max_N=tmax,
        adaptation_freeze_s=1.5),
    "autotune_pd": lambda tmax: AutotunePDController(P, AutotunePDGains(tilt_compensation=True), thrust_max_N=tmax,
                                                     adaptation_freeze_s=2.0),
}


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_variants_limits_ground_rates_schedule(name):
    """Options the missions may not exercise: sign() switching, the HOSMC's acceleration
    signals, exact and projected Design II regularisation, a freeze, the tilt compensation;
    saturated motors with a lag, the ground, a controller slower than the physics, a
    sparse record, a yawed and switching waypoint schedule, a wind."""
    params = dataclasses.replace(P, motor_time_constant_s=0.02)
    scen = Scenario(waypoints=(Waypoint((0.5, -0.3, 1.0)), Waypoint((1.0, 0.5, 1.5), 1.0005, 0.4)),
                    duration_s=3.0, params=params, control_period_steps=4, saturate=True, ground=True,
                    wind=make_wind("case2", params), initial_state=rest_state(params), record_every=7)
    ref = fly(VARIANTS[name](params.thrust_max_N), scen, path="reference")
    fast = fly(VARIANTS[name](params.thrust_max_N), scen)
    assert _same_flight(ref, fast) <= TOL_M
    # Ideal actuators, hovering start, every step (the thesis's settings) with a case I wind.
    scen = Scenario(waypoints=(Waypoint((1.0, 1.0, 1.0), 0.0, -0.2),), duration_s=2.0, wind=make_wind("case1", P))
    ref = fly(VARIANTS[name](None), scen, path="reference")
    fast = fly(VARIANTS[name](None), scen)
    assert _same_flight(ref, fast) <= TOL_M


def test_diverging_flight_same_end():
    """A diverging run (D2-II-0's coefficients, no adaptation) stops at the same step with the
    same reason on both paths."""
    gains = AdaptivePDGains(Cx=(1.0, 0.5, 1.0, 2.0), Cy=(-2.0, -1.0, 0.3, 1.0))
    scen = Scenario(waypoints=(Waypoint((0.5, 0.5, 0.5)),), duration_s=30.0, record_every=3)
    ref = fly(AdaptivePDController(P, gains, adaptation_freeze_s=0.0), scen, path="reference")
    fast = fly(AdaptivePDController(P, gains, adaptation_freeze_s=0.0), scen)
    assert ref.diverged and fast.diverged
    _same_flight(ref, fast)
    np.testing.assert_array_equal(np.asarray(ref.final_state), np.asarray(fast.final_state))


def _basin_like(cls, gains_cls, n=24, seed=3):
    """A batch controller with per-vehicle initial coefficients (as studies/basin.py builds it)."""
    rng = np.random.default_rng(seed)
    Cx = np.column_stack([rng.uniform(0.2, 2, n), rng.uniform(-1, 2, n), rng.uniform(0.2, 2, n), rng.uniform(0.2, 3, n)])
    Cy = np.column_stack([rng.uniform(-2, 1, n), rng.uniform(-2, 0, n), rng.uniform(0.2, 2, n), rng.uniform(0.2, 3, n)])
    gains = gains_cls(Cx=tuple(Cx.T), Cy=tuple(Cy.T), gamma_x=rng.uniform(0.005, 0.05, n))
    return lambda: cls(P, gains)


@pytest.mark.parametrize("make", [
    lambda: PIDController(P), lambda: SMCController(P), lambda: HOSMCController(P),
    _basin_like(AdaptivePDController, AdaptivePDGains), _basin_like(AutotunePDController, AutotunePDGains)],
    ids=["pid", "smc", "hosmc", "adaptive_pd", "autotune_pd"])
def test_batch_same_as_reference(make):
    """fly_batch: final states, divergence flags and times, and the controller's memory after
    the run (e.g. the adapted coefficients) equal the reference batch's."""
    n = 24
    rng = np.random.default_rng(0)
    wp = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-2, 2, n), rng.uniform(0.5, 2, n)])
    scen = Scenario(duration_s=4.0, wind=make_wind("case2", P))
    c_ref, c_fast = make(), make()
    ref = fly_batch(c_ref, wp, scen, path="reference", window_from_s=1.5)
    fast = fly_batch(c_fast, wp, scen, window_from_s=1.5)
    np.testing.assert_array_equal(ref.diverged, fast.diverged)
    # the settling window's largest error (the basin study's): the same, NaN where diverged
    np.testing.assert_allclose(fast.window_max_error_m, ref.window_max_error_m, rtol=0, atol=TOL_M)
    assert np.all(np.isnan(fast.window_max_error_m[fast.diverged]))
    assert np.all(fast.window_max_error_m[~fast.diverged] >= fast.final_error_m[~fast.diverged])
    np.testing.assert_array_equal(ref.diverged_at_s, fast.diverged_at_s)
    for a, b in zip(ref.final_state, fast.final_state):
        np.testing.assert_allclose(b, a, rtol=0, atol=TOL_M)
    np.testing.assert_allclose(fast.final_error_m, ref.final_error_m, rtol=0, atol=TOL_M)
    ok = ~ref.diverged
    for a, b in zip(c_ref.kernel_memory(), c_fast.kernel_memory()):
        np.testing.assert_allclose(np.broadcast_to(b, (n,))[ok], np.broadcast_to(a, (n,))[ok], rtol=0, atol=1e-9)


@pytest.mark.parametrize("make", [
    lambda: PIDController(P), lambda: SMCController(P), lambda: HOSMCController(P),
    _basin_like(AdaptivePDController, AdaptivePDGains), _basin_like(AutotunePDController, AutotunePDGains)],
    ids=["pid", "smc", "hosmc", "adaptive_pd", "autotune_pd"])
def test_continuous_batch_same_as_reference(make):
    """fly_batch, continuous (the basin study's "continuous" integration): the same final states,
    divergence flags and times, settling-window errors and memories as the reference batch (the
    Design II batch has diverging vehicles: put back and stopped alike)."""
    n = 24
    rng = np.random.default_rng(0)
    wp = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-2, 2, n), rng.uniform(0.5, 2, n)])
    scen = Scenario(duration_s=2.0, wind=make_wind("case2", P), integration="continuous")
    c_ref, c_fast = make(), make()
    ref = fly_batch(c_ref, wp, scen, path="reference", window_from_s=0.5)
    fast = fly_batch(c_fast, wp, scen, window_from_s=0.5)
    np.testing.assert_array_equal(ref.diverged, fast.diverged)
    np.testing.assert_array_equal(ref.diverged_at_s, fast.diverged_at_s)
    for a, b in zip(ref.final_state, fast.final_state):
        np.testing.assert_allclose(b, a, rtol=0, atol=TOL_M)
    np.testing.assert_allclose(fast.window_max_error_m, ref.window_max_error_m, rtol=0, atol=TOL_M)
    ok = ~ref.diverged
    for a, b in zip(c_ref.kernel_memory(), c_fast.kernel_memory()):
        np.testing.assert_allclose(np.broadcast_to(b, (n,))[ok], np.broadcast_to(a, (n,))[ok], rtol=0, atol=1e-9)
    if isinstance(c_ref, AdaptivePDController) and not isinstance(c_ref, AutotunePDController):
        assert ref.diverged.sum() >= 2


def test_batch_split_and_single_vehicle_agree():
    """A vehicle's result depends neither on the thread split nor on the batch around it."""
    n = 7
    wp = np.column_stack([np.linspace(-1, 1, n), np.linspace(1, -1, n), np.linspace(0.5, 2, n)])
    scen = Scenario(duration_s=2.0)
    one = compiled.fly_batch(HOSMCController(P), wp, scen, threads=1)
    two = compiled.fly_batch(HOSMCController(P), wp, scen, threads=2)
    for a, b in zip(one.final_state, two.final_state):
        np.testing.assert_array_equal(a, b)
    for i in (0, 3, 6):
        single = compiled.fly(HOSMCController(P), dataclasses.replace(scen, waypoints=(Waypoint(tuple(wp[i])),)))
        np.testing.assert_array_equal(np.array(single.final_state), np.array([s[i] for s in one.final_state]))


def test_reference_path_where_the_kernel_does_not_apply():
    """A subclass that overrides the law, a wind from outside sitl.world.wind, and continuous
    runs the continuous loop does not model (motor lag, ground; a batch) fly the reference
    loop (and say why)."""
    lag = dataclasses.replace(P, motor_time_constant_s=0.02)
    assert "motor lag" in compiled.supported(PIDController(lag), Scenario(params=lag, integration="continuous"))
    assert "ground" in compiled.supported(PIDController(P), Scenario(ground=True, integration="continuous"))
    assert compiled.supported(PIDController(P), Scenario(integration="continuous")) == ""

    class Mine(PIDController):
        def evaluate(self, t, state, reference):
            return super().evaluate(t, state, reference)

    assert "overrides evaluate" in compiled.supported(Mine(P), Scenario(integration="continuous"))

    class Spy(PIDController):
        calls = 0

        def update(self, t, state, reference):
            Spy.calls += 1
            return super().update(t, state, reference)

    assert "overrides update" in compiled.supported(Spy(P), Scenario())
    fly(Spy(P), Scenario(duration_s=0.01))
    assert Spy.calls == 10

    class MyWind:
        name = "mine"

        def external(self, t, s):
            return (0.0,) * 7

        def external_series(self, step0, dt, n):
            return np.zeros((7, n))

    assert "outside sitl.world.wind" in compiled.supported(PIDController(P), Scenario(wind=MyWind()))
    assert not direct.use_compiled(PIDController(P), Scenario(), path="reference")
    with pytest.raises(ValueError):
        direct.use_compiled(PIDController(P), Scenario(), path="fast")


def test_kernel_loop_as_plain_python():
    """MAVQUAD_NO_JIT=1: the same kernel loop runs as plain Python with the same result."""
    code = ("import numpy as np\n"
            "from mavquad.control.hosmc import HOSMCController\n"
            "from mavquad.vehicle import THESIS_QUADROTOR as P\n"
            "from studies import compiled, direct\n"
            "s = direct.Scenario(duration_s=0.3, control_period_steps=2)\n"
            "a = compiled.fly(HOSMCController(P), s)\n"
            "b = direct.fly(HOSMCController(P), s)\n"
            "assert not direct.use_compiled(HOSMCController(P), s)\n"
            "print(float(np.max(np.abs(a.record.position_m - b.record.position_m))))\n")
    env = dict(os.environ, MAVQUAD_NO_JIT="1")
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert float(out.stdout.strip()) <= TOL_M


# -- continuous integration (the controller at every RK4 stage): compiled == reference -------
def _continuous_runs():
    """Every direct continuous run of ``mavquad reproduce design1|2|3``: (id, mission, saturate,
    with internals). Designs II and III sample ``internals()`` at 10 Hz and record every 10 ms."""
    from studies import reproduce, reproduce_adaptive

    runs = {}
    for sid, (_, rs) in reproduce.SCENARIOS.items():
        for r in rs:
            runs.setdefault(r.key, (f"{sid}-{r.label}", reproduce.load_run_mission(r), r.saturate, False))
    for design in reproduce_adaptive.DESIGNS:
        for sc in reproduce_adaptive.SCENARIOS[design]:
            runs[sc.sid] = (sc.sid, load_mission(ROOT / "missions" / "thesis" / sc.mission), None, True)
    return list(runs.values())


CONTINUOUS_RUNS = _continuous_runs()
#: The reference continuous loop runs the laws in Python (~1 ms per 1 ms step): the runs are
#: compared over their first seconds (divergences, wind onsets and waypoint steps included:
#: D2-I diverges at 5.69 s); the whole runs are compared through the reports (docs/benchmarks.md).
CONTINUOUS_COMPARED_S = 6.0


def _fly_continuous_pair(mission, saturate, internals):
    out = []
    for path in ("reference", None):
        scenario, controller = scenario_from_mission(mission, saturate=saturate, integration="continuous")
        scenario = dataclasses.replace(scenario, duration_s=min(scenario.duration_s, CONTINUOUS_COMPARED_S),
                                       record_every=10 if internals else scenario.record_every)
        assert compiled.supported(controller, scenario) == ""
        res = fly(controller, scenario, path=path, internals_period_s=0.1 if internals else None)
        out.append((res, {k: float(v) for k, v in controller.internals().items()}))
    return out


@pytest.mark.parametrize("run", CONTINUOUS_RUNS, ids=[r[0] for r in CONTINUOUS_RUNS])
def test_reproduced_continuous_runs_bit_identical(run):
    """Every continuous run of the reproductions: the compiled loop and the reference loop give
    the same record bit for bit (the same operations in the same order, IEEE arithmetic without
    fast-math; the winds tabulated with the same functions at the same stage times), the same
    end, the same controller state after it and, for Designs II and III, the same 10 Hz
    internals samples."""
    _, mission, saturate, internals = run
    (ref, ref_int), (fast, fast_int) = _fly_continuous_pair(mission, saturate, internals)
    assert ref.status == fast.status and ref.reason == fast.reason
    for field in ("t_s", "position_m", "velocity_m_s", "euler_rad", "body_rates_rad_s", "motor_forces_N",
                  "reference_position_m", "wind_force_N"):
        np.testing.assert_array_equal(getattr(fast.record, field), getattr(ref.record, field), err_msg=field)
    np.testing.assert_array_equal(np.asarray(fast.final_state), np.asarray(ref.final_state))
    series, ref_series = fast.record.meta.pop("internals", None), ref.record.meta.pop("internals", None)
    assert fast.record.meta == ref.record.meta
    assert list(fast_int) == list(ref_int)
    np.testing.assert_array_equal(np.array(list(fast_int.values())), np.array(list(ref_int.values())))
    if internals:
        assert list(series) == list(ref_series) and len(series["t_s"]) > 10
        for k in series:  # NaN == NaN here (a diverging run's last samples)
            np.testing.assert_array_equal(np.asarray(series[k]), np.asarray(ref_series[k]), err_msg=k)


CONTINUOUS_SCENARIOS = {
    # Saturating motors (no lag: the continuous loop's model), a wind, a yawed and switching
    # waypoint schedule, a sparse record.
    "saturated": dict(waypoints=(Waypoint((0.5, -0.3, 1.0)), Waypoint((1.0, 0.5, 1.5), 1.0005, 0.4)),
                      duration_s=2.5, saturate=True, wind=make_wind("case2", P), record_every=7),
    # Ideal actuators with a case I wind, yawed.
    "ideal": dict(waypoints=(Waypoint((1.0, 1.0, 1.0), 0.0, -0.2),), duration_s=2.0, wind=make_wind("case1", P)),
}


@pytest.mark.parametrize("name", sorted(VARIANTS))
@pytest.mark.parametrize("setting", sorted(CONTINUOUS_SCENARIOS))
def test_continuous_variants_bit_identical(name, setting):
    """The options the missions may not exercise (sign(), the HOSMC's acceleration signals and
    anti-windup, exact and projected Design II regularisation, a freeze, the tilt
    compensation), continuous: the same record and final state bit for bit."""
    scen = Scenario(integration="continuous", **CONTINUOUS_SCENARIOS[setting])
    tmax = P.thrust_max_N if scen.saturate else None
    ref = fly(VARIANTS[name](tmax), scen, path="reference")
    fast = fly(VARIANTS[name](tmax), scen)
    assert ref.status == fast.status and ref.reason == fast.reason
    for field in ("t_s", "position_m", "velocity_m_s", "euler_rad", "motor_forces_N", "reference_position_m",
                  "wind_force_N"):
        np.testing.assert_array_equal(getattr(fast.record, field), getattr(ref.record, field), err_msg=field)
    np.testing.assert_array_equal(np.asarray(fast.final_state), np.asarray(ref.final_state))


def test_continuous_internal_state_is_the_start_of_the_kernel_memory():
    """The compiled continuous loop integrates ``kernel_memory()[:n]`` as ``internal_state()``."""
    for make in VARIANTS.values():
        c = make(None)
        x, m = c.internal_state(), c.kernel_memory()
        assert tuple(x) == tuple(m[:len(x)])
        c.set_internal_state(tuple(v + 0.25 for v in x))
        assert tuple(c.kernel_memory()[:len(x)]) == tuple(v + 0.25 for v in x)


def test_continuous_kernel_loop_as_plain_python():
    """MAVQUAD_NO_JIT=1: the compiled continuous loop runs as plain Python with the same result."""
    code = ("import numpy as np\n"
            "from mavquad.control.hosmc import HOSMCController\n"
            "from mavquad.vehicle import THESIS_QUADROTOR as P\n"
            "from studies import compiled, direct\n"
            "s = direct.Scenario(duration_s=0.3, integration='continuous', saturate=True)\n"
            "a = compiled.fly_continuous(HOSMCController(P, thrust_max_N=P.thrust_max_N), s)\n"
            "b = direct.fly(HOSMCController(P, thrust_max_N=P.thrust_max_N), s)\n"
            "assert not direct.use_compiled(HOSMCController(P), s)\n"
            "print(float(np.max(np.abs(a.record.position_m - b.record.position_m))))\n")
    env = dict(os.environ, MAVQUAD_NO_JIT="1")
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert float(out.stdout.strip()) == 0.0


def test_default_threads_follow_the_environment(monkeypatch):
    """A batch's threads: MAVQUAD_THREADS, else OMP_NUM_THREADS (Dask's nanny sets it to 1 in
    each worker), else the CPUs; a bad MAVQUAD_THREADS is an error, not a silent default."""
    monkeypatch.delenv("MAVQUAD_THREADS", raising=False)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert compiled.default_threads() >= 1
    monkeypatch.setenv("OMP_NUM_THREADS", "3,1")
    assert compiled.default_threads() == 3
    monkeypatch.setenv("MAVQUAD_THREADS", "2")
    assert compiled.default_threads() == 2
    monkeypatch.setenv("MAVQUAD_THREADS", "zero")
    with pytest.raises(ValueError, match="MAVQUAD_THREADS"):
        compiled.default_threads()


def test_one_process_at_a_time_compiles_a_kernel(tmp_path, monkeypatch):
    """compiled._compile_lock: an exclusive flock per kernel name (across processes; here two
    threads, each its own open file, which flock treats alike); the next holder gets it only
    when the first lets go, and another kernel's lock is free meanwhile."""
    import tempfile
    import threading
    import time

    monkeypatch.setenv("TMPDIR", str(tmp_path))
    monkeypatch.setattr(tempfile, "tempdir", None)  # gettempdir() reads TMPDIR again
    events = []
    with compiled._compile_lock("k1"):
        def second():
            with compiled._compile_lock("k1"):
                events.append("second")

        t = threading.Thread(target=second)
        t.start()
        with compiled._compile_lock("k2"):  # another kernel: not held up
            events.append("other")
        t.join(0.3)
        events.append("first done")
        assert t.is_alive()
    t.join(5.0)
    assert events == ["other", "first done", "second"]
    # and a process waits for this one's lock
    code = ("import sys, time; sys.path.insert(0, sys.argv[1]); import studies.compiled as c\n"
            "print('waiting', flush=True); t = time.monotonic()\n"
            "with c._compile_lock('k3'): print(time.monotonic() - t)")
    with compiled._compile_lock("k3"):
        p = subprocess.Popen([sys.executable, "-c", code, str(Path(__file__).resolve().parents[1])],
                             stdout=subprocess.PIPE, text=True, env={**os.environ, "TMPDIR": str(tmp_path)})
        assert p.stdout.readline() == "waiting\n"
        time.sleep(0.5)
    out, _ = p.communicate(timeout=60)
    assert p.returncode == 0 and float(out) >= 0.45
    assert (tmp_path / "mavquad-compile-locks" / "k3.lock").exists()
