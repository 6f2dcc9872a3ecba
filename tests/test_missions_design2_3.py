"""The Design II / III mission files fly what tests/test_design2_3.py measured (spec §9), through
the product's path: `mavquad sim --mission` (direct) and, for one, `mavquad sim --interface rates`."""

from __future__ import annotations

import json

import pytest

from mavquad.cli import main
from mavquad.mission import load_mission

D = "missions/thesis/"


@pytest.mark.parametrize("name, diverged", [
    ("adaptive_pd_case1_fixed", False),  # D2-I-0: the marginal set oscillates, does not diverge
    ("adaptive_pd_case2_fixed", True),  # D2-II-0: unstable without adaptation
    ("adaptive_pd_case2", True),  # D2-II: NOT reproduced, diverges with adaptation too
    ("autotune_pd_case1", False),  # D3-1: converges
    ("autotune_pd_case2_fixed", True),  # D3-2-0
])
def test_mission_direct_run(capsys, name, diverged):
    assert main(["sim", "--mission", D + name + ".toml", "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert m["diverged"] is diverged, m.get("reason")
    if name == "autotune_pd_case1":
        assert m["final_error_m"] < 0.02
    if name == "adaptive_pd_case1_fixed":
        assert 0.01 < max(m["max_deviation_axis_m"][:2]) < 0.2


def test_adaptive_missions_freeze_as_written():
    m = load_mission(D + "autotune_pd_case3.toml")
    assert m.controller.adaptation_freeze_s == 60.0 and m.controller.entry.adaptive
    assert [w.start_s for w in m.waypoints] == [None, 60.0]
    c = m.build_controller(m.vehicle_params())
    assert c.adaptation_freeze_s == 60.0
    found = load_mission(D + "adaptive_pd_case1_found.toml").controller.gains
    assert found.C4_projection is True and found.gamma_x == 0.3


def test_design3_flies_through_the_autopilot_rates_interface(capsys):
    """D3-1 through the SITL's inner loop (mavquad sim --interface rates, the bridge minus bytes):
    measured 0.46 cm final error, as the direct run's 0.3 cm."""
    assert main(["sim", "--mission", D + "autotune_pd_case1.toml", "--interface", "rates", "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert m["final_error_m"] < 0.02 and m["interface"] == "rates"
