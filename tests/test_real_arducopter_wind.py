"""A mission's [wind] on the real ArduCopter SITL: SIM_WIND_* set before the flight, the vehicle
pushed downwind while the bridge holds its position in GUIDED, the parameters restored after.

Needs the ArduCopter archive of tests/real_autopilots.py (skipped without it, as the other real
autopilot tests)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

import real_autopilots as ra
from mavquad.tlog import read_tlog

REPO = Path(__file__).resolve().parents[1]
MISSION = REPO / "missions/ardupilot/pid_hold_dryden.toml"


def _sim_wind_values(tlog: Path) -> list:
    """Every PARAM_VALUE of SIM_WIND_SPD the autopilot sent, in order."""
    return [round(m.param_value, 3) for _, m in read_tlog(tlog)
            if m.get_type() == "PARAM_VALUE" and m.param_id == "SIM_WIND_SPD"]


#: Of the shipped mission's 30 s: the drift is judged from 5 s on (real time: 18 s less of the
#: shared ArduCopter's chain, the suite's floor with the shared PX4's)
DURATION_S = 12.0


def test_wind_is_set_drifts_the_vehicle_and_is_restored(arducopter, tmp_path):
    mission = tmp_path / MISSION.name
    mission.write_text(ra.with_duration(MISSION.read_text(), DURATION_S, MISSION))
    flight = ra.fly(arducopter, mission, tmp_path / "out")
    assert flight.returncode == 0, flight.describe()
    speeds = _sim_wind_values(tmp_path / "out" / "flight.tlog")
    # read (the SITL's own value), set to the mission's 5 m/s, and put back after the flight
    assert len(speeds) >= 3 and 5.0 in speeds and speeds[-1] == speeds[0] != 5.0, speeds
    with open(tmp_path / "out" / "record.csv") as f:
        rows = list(csv.DictReader(f))
    t = np.array([float(r["t_s"]) for r in rows])
    x = np.array([float(r["x"]) for r in rows])
    y = np.array([float(r["y"]) for r in rows])
    late = t > 5.0
    # from the west (270 deg): pushed east (+x); measured +0.29 m mean (calm: 1.3 cm rms)
    assert np.mean(x[late]) > 0.1, (np.mean(x[late]), np.mean(y[late]))
    assert abs(np.mean(y[late])) < 0.5 * np.mean(x[late])
