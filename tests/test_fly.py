"""`mavquad fly`: a thesis mission through MAVLink against the built-in SITL, tlog and report."""

from __future__ import annotations

import json
import os

import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from mavquad.cli import main  # noqa: E402


def test_fly_pid_waypoint_mission_writes_tlog_and_metrics(tmp_path, capsys):
    assert main(["fly", "missions/thesis/pid_waypoint.toml", "--out", str(tmp_path), "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    # Offboard from 2.5 m, (1, 1, 1) relative to there, 15 s: the PID as in the direct run (5.7 mm)
    assert metrics["final_error_m"] < 0.02, metrics
    assert metrics["connect"] == "built-in SITL" and metrics["interface"] == "attitude"
    for name in ("flight.tlog", "summary.json", "record.csv", "figures/position.png"):
        assert (tmp_path / name).stat().st_size > 0
    # The tlog, read back by pymavlink: both directions, the handshakes, the setpoints, the reference.
    log = mavutil.mavlink_connection(str(tmp_path / "flight.tlog"))
    seen = {}
    while True:
        m = log.recv_match()
        if m is None:
            break
        key = (m.get_type(), m.get_srcSystem())
        seen[key] = seen.get(key, 0) + 1
    assert seen[("COMMAND_LONG", 245)] >= 4  # arm, takeoff, offboard, hold, land
    assert seen[("COMMAND_ACK", 1)] >= 4
    assert seen[("SET_ATTITUDE_TARGET", 245)] > 15 * 250 * 0.9
    assert seen[("NAMED_VALUE_FLOAT", 245)] > 3 * 10 * 15 * 0.9  # the reference at 10 Hz
    assert seen[("HEARTBEAT", 1)] > 10
    assert seen[("SERVO_OUTPUT_RAW", 1)] > 15 * 10 * 0.9  # the motors, PX4's onboard 10 Hz
    # The record's motor forces come from it: at the end, hovering, they carry the weight.
    import numpy as np

    flown = np.loadtxt(tmp_path / "record.csv", delimiter=",", skiprows=1)
    header = (tmp_path / "record.csv").read_text().splitlines()[0].split(",")
    forces = flown[:, [header.index(f"F{i}") for i in (1, 2, 3, 4)]]
    assert np.isfinite(forces[-100:]).all()
    from mavquad.vehicle import THESIS_QUADROTOR as P
    assert forces[-100:].sum(axis=1).mean() == pytest.approx(P.weight_N, rel=0.03)
    assert metrics["control_effort_N2s"] is not None and metrics["max_motor_force_N"] <= P.motor_force_max_N
    # and by mavlogdump.py, as a user would: both directions of the handshake
    import importlib.util
    import subprocess
    import sys
    from pathlib import Path

    if importlib.util.find_spec("pymavlink.tools.mavlogdump") is not None:
        cmd = [sys.executable, "-m", "pymavlink.tools.mavlogdump"]
    else:
        cmd = [sys.executable, str(Path(sys.executable).with_name("mavlogdump.py"))]
    out = subprocess.run(cmd + ["--show-source", "--types", "COMMAND_LONG,COMMAND_ACK", str(tmp_path / "flight.tlog")],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "COMMAND_LONG" in out.stdout and "srcSystem=245" in out.stdout
    assert "COMMAND_ACK" in out.stdout and "srcSystem=1" in out.stdout


def test_fly_refuses_a_direct_only_mission(tmp_path, capsys):
    bad = tmp_path / "hover.toml"
    text = open("missions/thesis/pid_waypoint.toml").read()
    bad.write_text(text.replace('mode = "takeoff"', 'mode = "hover"').replace("altitude_m = 2.5", ""))
    assert main(["fly", str(bad), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "start.mode" in err and "Traceback" not in err


def test_fly_bad_connection_is_a_clear_error(tmp_path, capsys):
    assert main(["fly", "missions/thesis/pid_waypoint.toml", "--connect", "tcp:256.1.1.1:5760",
                 "--out", str(tmp_path)]) in (1, 2)
    err = capsys.readouterr().err
    assert "mavquad" in err and "Traceback" not in err


def test_same_mission_against_a_lockstep_sitl_process_is_deterministic(tmp_path, capsys):
    """Changing only the connection string: the SITL as its own process on UDP (`mavquad sitl
    --lockstep`, `mavquad fly --connect URL --lockstep`), flown twice: the same flight bit for bit,
    whatever the machine's load (its clock is the vehicle's). Realtime flights over UDP:
    tests/test_faults.py, tests/test_link.py."""
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    instance = 13
    flown = []
    for run in range(2):
        log = open(tmp_path / f"sitl{run}.log", "w")
        proc = subprocess.Popen([sys.executable, "-m", "sitl", "--lockstep", "--lockstep-idle-step-ms", "20",
                                 "--instance", str(instance), "--no-gcs"],
                                cwd=repo, stdout=log, stderr=subprocess.STDOUT)
        try:
            rc = main(["fly", str(repo / "missions/thesis/pid_waypoint.toml"), "--connect",
                       f"udpin:127.0.0.1:{14540 + instance}", "--lockstep", "--out", str(tmp_path / f"out{run}"),
                       "--json"])
            assert rc == 0, capsys.readouterr().err
            metrics = json.loads(capsys.readouterr().out)
            assert metrics["final_error_m"] < 0.02, metrics
            assert metrics["connect"] == f"udpin:127.0.0.1:{14540 + instance}"
            flown.append((metrics["final_error_m"], metrics["max_deviation_m"], metrics["rms_error_m"],
                          (tmp_path / f"out{run}" / "record.csv").read_text()))
        finally:
            proc.terminate()
            proc.wait(10)
            log.close()
    assert flown[0] == flown[1]
    # without --connect there is nothing to step but the built-in SITL, which is lockstep already
    assert main(["fly", str(repo / "missions/thesis/pid_waypoint.toml"), "--lockstep"]) == 2
    assert "--lockstep needs --connect" in capsys.readouterr().err


def test_example_api_script_flies_the_embedded_sitl(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, str(repo / "missions/examples/offboard_api.py"), "--tlog",
                          str(tmp_path / "f.tlog")], cwd=repo, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout.strip().splitlines()[-1])
    assert summary["ok"] and max(summary["corner_errors_m"]) < 0.3, summary
    assert (tmp_path / "f.tlog").stat().st_size > 10000


def test_plot_from_the_tlog_agrees_with_the_flight(tmp_path, capsys):
    assert main(["fly", "missions/thesis/pid_waypoint.toml", "--out", str(tmp_path), "--json"]) == 0
    flown = json.loads(capsys.readouterr().out)
    assert main(["plot", str(tmp_path / "flight.tlog"), "--json"]) == 0
    replayed = json.loads(capsys.readouterr().out)
    # The same flight read back from the tlog alone: same end point, same overshoot.
    assert abs(replayed["final_error_m"] - flown["final_error_m"]) < 0.005
    assert abs(replayed["overshoot_m"] - flown["overshoot_m"]) < 0.01
    # motor forces from SERVO_OUTPUT_RAW in both (the record holds the last one per step)
    assert replayed["max_motor_force_N"] == pytest.approx(flown["max_motor_force_N"], abs=0.01)
    assert replayed["control_effort_N2s"] == pytest.approx(flown["control_effort_N2s"], rel=0.02)
    # the controller's internals (the PID's integrators) are in the tlog at 10 Hz
    from mavquad.flightlog import record_from_tlog

    internals = record_from_tlog(tmp_path / "flight.tlog").meta["internals"]
    assert {"i_x", "i_y", "i_z", "i_phi", "i_theta"} <= set(internals)
    assert len(internals["i_x"]["values"]) >= 14 * 10
    assert internals["i_z"]["t_s"][0] >= 0.0  # on the offboard clock
    assert (tmp_path / "tlog_position.png").stat().st_size > 0
    assert main(["plot", str(tmp_path / "missing.tlog")]) == 2


@pytest.mark.parametrize("interface", ["attitude", "rates"])
def test_mavlink_lockstep_matches_the_same_flight_in_process(tmp_path, capsys, interface):
    """Equivalence: the PID flown through MAVLink in lockstep vs the same PID calling the SITL's
    autopilot directly (no MAVLink), in each interface. What differs is only the wire: float32
    fields, frames converted and back. Reported, and within 5 cm RMS."""
    import math

    import numpy as np
    from pymavlink.dialects.v20 import common as M

    from mavquad.control.pid import PIDController
    from mavquad.control.rates import rate_setpoint_from_torque
    from mavquad.control.types import AttitudeTarget, Reference, State
    from mavquad.frames import (body_rates_frd_to_flu, euler_from_quaternion, position_ned_to_enu,
                                quaternion_ned_frd_to_enu_flu, velocity_ned_to_enu)
    from mavquad.link.setpoints import attitude_setpoint
    from mavquad.vehicle import THESIS_QUADROTOR
    from sitl.vehicle import SitlVehicle

    mission = tmp_path / "m.toml"
    mission.write_text(open("missions/thesis/pid_waypoint.toml").read().replace(
        'interface = "attitude"', f'interface = "{interface}"'))
    assert main(["fly", str(mission), "--out", str(tmp_path), "--json"]) == 0
    capsys.readouterr()
    flown = np.loadtxt(tmp_path / "record.csv", delimiter=",", skiprows=1)
    t_fly, p_fly = flown[:, 0], flown[:, 1:4]

    v = SitlVehicle()
    a = v.autopilot
    v.advance_to(a.ready_delay_s + 0.1)  # arming is accepted after the readiness delay (as on PX4)
    assert a.command(v.t_s, M.MAV_CMD_COMPONENT_ARM_DISARM, (1,) + (math.nan,) * 6) == 0
    assert a.command(v.t_s, M.MAV_CMD_NAV_TAKEOFF, (math.nan,) * 7) == 0
    while a.nav_state.value != "AUTO.LOITER":
        v.advance_to(v.t_s + 0.004)

    def state(t, origin):
        e = v.estimate
        x, y, z = position_ned_to_enu(*e.position_ned)
        q = quaternion_ned_frd_to_enu_flu(*e.q_ned_frd)
        return State(t, (x - origin[0], y - origin[1], z - origin[2]), velocity_ned_to_enu(*e.velocity_ned), q,
                     euler_from_quaternion(*q), body_rates_frd_to_flu(*e.rates_frd))

    origin = state(0.0, (0.0, 0.0, 0.0)).position_m
    pid = PIDController(THESIS_QUADROTOR, thrust_max_N=THESIS_QUADROTOR.thrust_max_N)
    pid.reset(state(0.0, origin), 0.0)
    goal = Reference((1.0, 1.0, 1.0))
    t, rows, switched = 0.0, [], False
    while t < 15.0:
        s = state(t, origin)
        target = pid.position_loop(t, s, goal)
        if interface == "rates":
            torque = pid.attitude_loop(t, s, target).torque_Nm
            target = AttitudeTarget(target.thrust_N, target.attitude_q,
                                    rate_setpoint_from_torque(THESIS_QUADROTOR, s.body_rates_rad_s, torque))
        f = attitude_setpoint(target, THESIS_QUADROTOR.weight_N, 0.5, interface)
        assert a.set_attitude_target(v.t_s, f.type_mask, f.q, f.body_rates_frd, f.thrust) is None
        if not switched:
            assert a.command(v.t_s, M.MAV_CMD_DO_SET_MODE, (129, 6, 0, 0, 0, 0, 0)) == 0
            switched = True
        rows.append((t, *s.position_m))
        v.advance_to(v.t_s + 0.004)
        t += 0.004
    direct = np.array(rows)
    p_direct = np.column_stack([np.interp(t_fly, direct[:, 0], direct[:, k]) for k in (1, 2, 3)])
    rms = float(np.sqrt(np.mean(np.sum((p_fly - p_direct) ** 2, axis=1))))
    with capsys.disabled():
        print(f"\n{interface}: MAVLink lockstep vs in-process, same PID and autopilot: RMS difference {rms * 100:.2f} cm")
    assert rms < 0.05

    # The product's own in-process run: `mavquad sim --interface` flies the same mission through
    # the same Offboard API and SITL, messages handed over as objects instead of bytes.
    sim_out = tmp_path / "sim"
    capsys.readouterr()
    assert main(["sim", "--mission", str(mission), "--interface", interface, "--out", str(sim_out), "--json"]) == 0
    sim_metrics = json.loads(capsys.readouterr().out)
    assert sim_metrics["interface"] == interface and not sim_metrics["diverged"]
    simmed = np.loadtxt(sim_out / "record.csv", delimiter=",", skiprows=1)
    assert simmed.shape == flown.shape  # same steps: lockstep on the same clock
    rms_sim = float(np.sqrt(np.mean(np.sum((p_fly - simmed[:, 1:4]) ** 2, axis=1))))
    with capsys.disabled():
        print(f"{interface}: mavquad fly vs mavquad sim --interface {interface}: RMS difference {rms_sim * 1e6:.1f} µm")
    # only the wire differs (float32 fields): far below the 5 cm, but not zero
    assert rms_sim < 0.005


@pytest.mark.wallclock
def test_ctrl_c_hands_control_back_and_exits_130(tmp_path):
    """Ctrl-C while `mavquad fly --connect` is flying: Hold, a message saying so, exit 130."""
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    instance = 16
    log = open(tmp_path / "sitl.log", "w")
    # arming accepted at once: the subject is Ctrl-C on the wall clock, not PX4's boot wait
    sitl = subprocess.Popen([sys.executable, "-m", "sitl", "--instance", str(instance), "--no-gcs", "--ready-delay", "0"],
                            cwd=repo, stdout=log, stderr=subprocess.STDOUT)
    try:
        # SIGINT as in a terminal, also when the test runner was started with it ignored (a
        # background job of a non-interactive shell: Python then installs no KeyboardInterrupt)
        fly = subprocess.Popen([sys.executable, "-m", "mavquad", "fly", "missions/thesis/pid_waypoint.toml",
                                "--connect", f"udpin:127.0.0.1:{14540 + instance}", "--out", str(tmp_path / "out")],
                               cwd=repo, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        deadline = time.monotonic() + 60
        progress = ""
        while "t =   2" not in progress:  # wait until offboard has flown 2 s
            assert time.monotonic() < deadline and fly.poll() is None, "mavquad fly did not get going"
            progress += fly.stderr.read(1)
        fly.send_signal(signal.SIGINT)
        out, err = fly.communicate(timeout=30)
        err = progress + err
        assert fly.returncode == 130, err
        assert "handing control back to the autopilot (HOLD): interrupted (Ctrl-C)" in err
        assert "Traceback" not in err
        assert (tmp_path / "out" / "flight.tlog").stat().st_size > 0
    finally:
        sitl.terminate()
        sitl.wait(10)
        log.close()


def test_loss_of_control_is_an_abort_with_exit_1(tmp_path, capsys):
    """D2-II-0 (Design II, an unstable coefficient set, adaptation off) through the bridge: the
    vehicle tips over within seconds; `mavquad fly` hands control back and says so, exit 1."""
    code = main(["fly", "missions/thesis/adaptive_pd_case2_fixed.toml", "--out", str(tmp_path), "--json",
                 "--max-attitude", "45"])
    err = capsys.readouterr().err
    assert code == 1 and "Traceback" not in err
    assert "loss of control: the vehicle is tilted" in err and "beyond 45°" in err
    assert (tmp_path / "flight.tlog").stat().st_size > 0
    with pytest.raises(SystemExit) as e:  # argparse: a clean usage error
        main(["fly", "missions/thesis/pid_waypoint.toml", "--max-attitude", "-1"])
    assert e.value.code == 2 and "--max-attitude" in capsys.readouterr().err



def test_one_flight_process_runs_the_sitl_kernels_as_python_unless_asked(tmp_path):
    """`mavquad fly` on the built-in SITL, as its own process: numba is not imported (its ~120 MB
    of RSS buy nothing on one flight: mavquad._jit.prefer_python_for_one_flight); MAVQUAD_NO_JIT=0
    asks for the compiled kernels. The same flight to the bit either way."""
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    mission = tmp_path / "short.toml"
    mission.write_text((repo / "missions/thesis/pid_sitl_waypoint.toml").read_text()
                       .replace("duration_s = 15.0", "duration_s = 3.0"))
    code = ("import sys; from mavquad.cli import main; rc = main(); "
            "print('numba loaded:', 'numba' in sys.modules); sys.exit(rc)")
    summaries = {}
    for no_jit, numba_loaded in ((None, False), ("0", True)):
        env = {k: v for k, v in os.environ.items() if k != "MAVQUAD_NO_JIT"}
        if no_jit is not None:
            env["MAVQUAD_NO_JIT"] = no_jit
        run = tmp_path / f"run-{no_jit}"
        out = subprocess.run([sys.executable, "-c", code, "fly", str(mission), "--out", str(run), "--quiet",
                              "--no-figures"], cwd=repo, env=env, capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr
        assert f"numba loaded: {numba_loaded}" in out.stdout
        summaries[no_jit] = json.loads((run / "summary.json").read_text())
        assert summaries[no_jit]["outcome"] == "completed"
    assert summaries[None]["final_error_m"] == summaries["0"]["final_error_m"]
    assert summaries[None]["rms_error_m"] == summaries["0"]["rms_error_m"]
