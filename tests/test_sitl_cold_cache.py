"""A user's first `mavquad sitl` after installing: numba's cache is empty, and the SITL still never
stalls mid-flight, because it compiles every kernel it calls before its first HEARTBEAT
(sitl.vehicle.warm_kernels) and says so if one compiles later (sitl.vehicle.watch_compiles).

Realtime by subject (the stall is a wall-clock one), so marked ``wallclock``; what is asserted
is not a time but where the compile happened: the kernels are in the cache when the first
HEARTBEAT arrives, and nothing compiles during the flight.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
COLD = 12  # PX4 instance: ports 14592 -> 14552, system id 13

MISSION = """
[mission]
name = "cold"
duration_s = 3.0
[vehicle]
preset = "thesis"
[controller]
name = "pid"
interface = "attitude"
rate_hz = 250.0
[start]
mode = "takeoff"
altitude_m = 1.5
[[waypoints]]
position_m = [0.5, 0.0, 0.5]
"""


@pytest.mark.wallclock
def test_a_cold_numba_cache_compiles_before_the_first_heartbeat_and_never_in_flight(
        tmp_path, monkeypatch, sitl_process, mav_client):
    cache = tmp_path / "numba-cache"
    cache.mkdir()
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(cache))  # the SITL and the bridge below: a fresh install
    sitl = sitl_process(COLD, "--ready-delay", 0)
    client = mav_client(sitl.url, target_system=sitl.system_id)
    client.wait_heartbeat(timeout=60)
    # the inner loop (first called when the vehicle arms) is compiled and on disk already
    cached = {p.name.split("-")[0] for p in cache.rglob("*.nbi")}
    for kernel in ("inner_loop._inner_loop", "land_detector._land_detect", "physics._step_one_n_py"):
        assert kernel in cached, sorted(cached)
    client.close()

    mission = tmp_path / "cold.toml"
    mission.write_text(MISSION)
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "mavquad", "fly", str(mission), "--connect", sitl.url, "--out", str(out)],
                       cwd=REPO_ROOT, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "summary.json").read_text())["outcome"] == "completed"
    sitl.stop()
    log = sitl.stderr()
    assert "numba compiled" not in log, log  # no kernel compiled after the first heartbeat
    assert "cannot keep up" not in log, log
