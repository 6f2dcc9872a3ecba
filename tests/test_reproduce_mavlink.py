"""`mavquad reproduce design1 --via mavlink`: the D1 runs through the bridge, side by side with direct."""

from __future__ import annotations

import json

import pytest

import studies.reproduce as rep
from mavquad.cli import main


@pytest.fixture(scope="module")
def d1_0():
    return rep.reproduce_design1(out_dir=None, via="mavlink", jobs=2, scenarios=("D1-0",))


def test_every_controller_flies_both_interfaces_next_to_its_direct_run(d1_0):
    runs = d1_0["scenarios"]["D1-0"]
    assert set(runs) == {"hosmc", "smc", "pid"}
    for label, m in runs.items():
        assert m["via"] == "direct" and m["final_error_m"] < 0.02  # the thesis setting, unchanged
        assert set(m["mavlink"]) == {"attitude", "rates"}, label
        for itf, x in m["mavlink"].items():
            assert x["via"] == "mavlink" and x["interface"] == itf
            assert x["status"] in ("completed", "aborted")
            if x["status"] == "completed":
                # motor forces measured at every control step (SERVO_OUTPUT_RAW at the control rate)
                assert x["control_effort_N2s"] is not None and x["max_motor_force_N"] is not None
    # the PID flies the waypoint through MAVLink in both interfaces (measured 0.3 / 0.5 cm)
    for itf in ("attitude", "rates"):
        assert runs["pid"]["mavlink"][itf]["final_error_m"] < 0.02
    # the checks are the direct runs' (the thesis's setting)
    assert d1_0["checks"]["D1-0"]["passed"]


def test_markdown_puts_direct_and_mavlink_side_by_side(d1_0):
    md = rep.markdown_table(d1_0)
    assert "Direct vs through MAVLink" in md
    row = next(line for line in md.splitlines() if line.startswith("| pid |") and line.count("|") == 9)
    assert "n/a" not in row


def test_aborted_run_has_a_status_and_no_numbers(monkeypatch):
    from mavquad.offboard import SafetyAbort

    def abort(*a, **k):
        raise SafetyAbort("geofence: test")

    monkeypatch.setattr("sitl.embedded.fly_embedded", abort)
    mission = rep.load_run_mission(rep.Run("pid", "pid_tuned_waypoint.toml"))
    record, status, reason = rep.run_mission(mission, via="mavlink")
    assert record is None and status == "aborted" and "geofence" in reason
    m = rep.run_metrics(record, status, reason, mission)
    assert m["final_error_m"] is None and m["max_deviation_axis_m"] == [None, None, None]
    json.dumps(rep._json_safe(m))
    # a Case I mission (whose metrics add the motor-speed windows) aborted too
    case1 = rep.load_run_mission(rep.Run("hosmc", "hosmc_wind_case1.toml"))
    m = rep.run_metrics(None, "aborted", "loss of control", case1)
    assert m["status"] == "aborted" and "motor_speed_windows" not in m


def test_cli_via_choices():
    from mavquad.cli import build_parser

    assert build_parser().parse_args(["reproduce", "design1", "--via", "mavlink"]).via == "mavlink"
    with pytest.raises(SystemExit):
        main(["reproduce", "design1", "--via", "bogus"])
