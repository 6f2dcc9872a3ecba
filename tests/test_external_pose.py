"""The external position source (issue 22, part 3): the pose messages, the sim-truth relay, the
forwarder's pacing, the parameter checks, and `mavquad fly --external-position sim-truth` against
the built-in SITL (its estimate follows the forwarded ODOMETRY), read back from the tlog."""

from __future__ import annotations

import json
import math
import time
import os
import statistics

import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from mavquad.cli import main  # noqa: E402
from mavquad.link import ardupilot, px4  # noqa: E402
from mavquad.link.external_pose import (ExternalPosition, Pose, PoseForwarder, TruthRelay,  # noqa: E402
                                        odometry_fields, pose_from_thesis, vision_position_estimate_fields)
from mavquad.link.telemetry import Truth  # noqa: E402
from mavquad.mission import MissionError, parse_mission  # noqa: E402

MISSION = "missions/thesis/pid_waypoint.toml"
S = math.sqrt(0.5)


def _wire(msg_fields: dict, encode):
    """Pack with pymavlink and parse the bytes back, as the autopilot receives them."""
    mav = mavlink.MAVLink(None, srcSystem=245, srcComponent=191)
    m = encode(mav, **msg_fields)
    return mav.parse_char(m.pack(mav))


def test_odometry_for_a_known_pose_hand_checked():
    # Thesis frame: 1 m east, 2 m north, 3 m up, yawed +90 deg (nose north), moving 0.5 m/s north.
    pose = pose_from_thesis((1.0, 2.0, 3.0), (S, 0.0, 0.0, S), (0.0, 0.5, 0.0), time_s=12.5)
    assert pose.position_ned_m == (2.0, 1.0, -3.0)  # north, east, down
    assert pose.q_ned_frd == pytest.approx((1.0, 0.0, 0.0, 0.0), abs=1e-12)  # nose north: NED yaw 0
    m = _wire(odometry_fields(pose), lambda mav, **f: mav.odometry_encode(**f))
    assert m.get_type() == "ODOMETRY" and m.time_usec == 12_500_000
    assert (m.frame_id, m.child_frame_id) == (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD)
    assert m.estimator_type == mavlink.MAV_ESTIMATOR_TYPE_VISION  # PX4: vehicle_visual_odometry (EKF2)
    assert (m.x, m.y, m.z) == (2.0, 1.0, -3.0)
    assert list(m.q) == pytest.approx([1.0, 0.0, 0.0, 0.0], abs=1e-7)
    # velocity in the child frame, body FRD: nose north, so north is body forward
    assert (m.vx, m.vy, m.vz) == pytest.approx((0.5, 0.0, 0.0), abs=1e-7)
    assert math.isnan(m.pose_covariance[0]) and math.isnan(m.velocity_covariance[0])  # unknown: EKF2's parameters
    assert math.isnan(m.rollspeed)


def test_odometry_body_velocity_of_a_vehicle_facing_east():
    # Thesis yaw 0 = nose east = NED yaw +90 deg; moving north is moving to the vehicle's left (body -y FRD).
    pose = pose_from_thesis((0.0, 0.0, 1.0), (1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0))
    assert pose.q_ned_frd == pytest.approx((S, 0.0, 0.0, S), abs=1e-12)
    f = odometry_fields(pose)
    assert (f["vx"], f["vy"], f["vz"]) == pytest.approx((0.0, -1.0, 0.0), abs=1e-12)
    no_velocity = odometry_fields(pose_from_thesis((0, 0, 1), (1, 0, 0, 0)))
    assert all(math.isnan(no_velocity[k]) for k in ("vx", "vy", "vz"))


def test_vision_position_estimate_for_a_known_pose():
    pose = pose_from_thesis((1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0), time_s=1.0)  # nose east
    m = _wire(vision_position_estimate_fields(pose), lambda mav, **f: mav.vision_position_estimate_encode(**f))
    assert m.get_type() == "VISION_POSITION_ESTIMATE" and m.usec == 1_000_000
    assert (m.x, m.y, m.z) == (2.0, 1.0, -3.0)
    assert (m.roll, m.pitch) == pytest.approx((0.0, 0.0), abs=1e-7)
    assert m.yaw == pytest.approx(math.pi / 2, abs=1e-6)  # east, clockwise from north
    assert list(m.covariance) == [0.0] * 21  # no NaN to ArduPilot


@pytest.mark.parametrize("bad", [dict(position_m=(0, 0)), dict(position_m=(0, math.nan, 0)),
                                 dict(q=(0, 0, 0, 0)), dict(velocity_m_s=(1, 2, math.inf))])
def test_pose_from_thesis_refuses_bad_input(bad):
    args = dict(position_m=(0, 0, 1), q=(1, 0, 0, 0), velocity_m_s=None) | bad
    with pytest.raises(ValueError, match="external pose"):
        pose_from_thesis(args["position_m"], args["q"], args["velocity_m_s"])


def _truth(t_ms, north=0.0):
    return Truth(t_ms, (north, 0.0, -1.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0, 0, 0, "test")


def test_relay_delays_each_sample_by_its_latency():
    relay = TruthRelay(latency_s=0.05)
    samples = [_truth(i * 20.0, north=float(i)) for i in range(13)]
    out = []
    for k in range(0, 250):  # 1 ms ticks; a truth sample every 20 ms
        now = k * 1e-3
        if k % 20 == 0:
            assert relay.push(now, samples[k // 20])
            assert not relay.push(now, samples[k // 20])  # the same sample twice is taken once
        pose = relay.pop_due(now)
        if pose is not None:
            out.append((now, pose.position_ned_m[0], pose.time_s))
    # sample i (received at 20 i ms) comes out at 20 i + 50 ms, stamped with its own time
    assert [n for _, n, _ in out] == [float(i) for i in range(len(out))]
    assert [round(t * 1e3) for t, _, _ in out] == [20 * i + 50 for i in range(len(out))]
    assert all(abs(stamp - (t - 0.05)) < 1e-9 for t, _, stamp in out)


def test_relay_noise_is_seeded_and_of_the_asked_sigma():
    def run(seed):
        relay = TruthRelay(noise_m=0.02, seed=seed)
        values = []
        for i in range(3000):
            relay.push(i * 0.02, _truth(i * 20.0))
            values.append(relay.pop_due(i * 0.02).position_ned_m)
        return values

    a, b, c = run(7), run(7), run(8)
    assert a == b and a != c
    for axis, true in zip(range(3), (0.0, 0.0, -1.0)):
        errs = [p[axis] - true for p in a]
        assert abs(statistics.fmean(errs)) < 0.02 * 4 / math.sqrt(3000)
        assert statistics.pstdev(errs) == pytest.approx(0.02, rel=0.05)
    quiet = TruthRelay(seed=7)
    quiet.push(0.0, _truth(0.0, north=1.5))
    assert quiet.pop_due(0.0).position_ned_m == (1.5, 0.0, -1.0)  # no noise asked: none added


def test_forwarder_sends_at_its_rate_and_never_a_pose_twice():
    fwd = PoseForwarder(rate_hz=50.0)
    sent = []
    for k in range(1000):  # 4 ms ticks (250 Hz) for 4 s; a new pose every tick
        now = k * 0.004
        fwd.offer(Pose(now, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)))
        p = fwd.due(now)
        if p is not None:
            sent.append(p.time_s)
    assert 50 * 4 <= len(sent) <= 50 * 4 * 1.12  # at most 0.9 / rate apart: 50 Hz on a 4 ms grid
    assert len(set(sent)) == len(sent)
    assert fwd.due(4.0) is None  # nothing new offered: nothing sent
    # a source at the forwarder's own rate, its poses arriving with a jitter: each goes out on arrival
    same = PoseForwarder(rate_hz=50.0)
    waits = []
    for i in range(200):
        arrival = i * 0.02 + (0.003 if i % 3 else -0.003)
        same.offer(Pose(arrival, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)))
        p = same.due(arrival)
        waits.append(p is not None and p.time_s == arrival)
    assert all(waits)
    with pytest.raises(ValueError, match="rate"):
        PoseForwarder(rate_hz=1000.0)


def test_px4_and_ardupilot_parameter_needs():
    relay = ExternalPosition("sim-truth", latency_ms=20.0, noise_m=0.005)
    needs = {n.name: n for n in px4.external_position_params(relay)}
    stock = {"EKF2_EV_CTRL": 15, "EKF2_HGT_REF": 1, "EKF2_GPS_CTRL": 7, "EKF2_BARO_CTRL": 1, "EKF2_EVP_NOISE": 0.1,
             "EKF2_EV_DELAY": 0}
    wanted = {"EKF2_EV_CTRL": 15, "EKF2_HGT_REF": 3, "EKF2_GPS_CTRL": 0, "EKF2_BARO_CTRL": 0, "EKF2_EVP_NOISE": 0.01,
              "EKF2_EV_DELAY": 20}
    assert set(needs) == set(stock)
    for name, value in stock.items():
        n = needs[name]
        assert n.ok(value) == (name == "EKF2_EV_CTRL"), name
        assert n.wanted(value) == pytest.approx(wanted[name]), name
        assert n.ok(n.wanted(value)), name
    assert not needs["EKF2_EV_CTRL"].ok(8) and needs["EKF2_EV_CTRL"].wanted(8) == 11  # its yaw bit stays
    assert needs["EKF2_GPS_CTRL"].wanted(15) == 8  # dual-antenna heading stays
    assert {n.name for n in px4.external_position_params(ExternalPosition("api"))} == {
        "EKF2_EV_CTRL", "EKF2_HGT_REF", "EKF2_GPS_CTRL", "EKF2_BARO_CTRL"}  # the API's source: its own noise and latency
    ap = {n.name: n for n in ardupilot.external_position_params(relay)}
    assert ap["VISO_TYPE"].at_boot and not ap["VISO_TYPE"].ok(0) and ap["VISO_TYPE"].wanted(0) == 1
    assert all(ap[k].wanted(0) == 6 and ap[k].at_boot for k in ("EK3_SRC1_POSXY", "EK3_SRC1_POSZ", "EK3_SRC1_YAW"))
    assert not ap["VISO_DELAY_MS"].at_boot
    assert ap["VISO_DELAY_MS"].wanted(10) == 30


def test_mission_external_position_table():
    base = open(MISSION).read()
    m = parse_mission(base + '\n[external_position]\nsource = "sim-truth"\nlatency_ms = 20.0\nnoise_m = 0.01\n')
    e = m.external_position
    assert (e.source, e.rate_hz, e.latency_ms, e.noise_m, e.seed) == ("sim-truth", 50.0, 20.0, 0.01, 0)
    assert parse_mission(base).external_position.source is None
    assert any("external_position: ignored in direct runs" in n for n in m.notices_for_direct())
    for extra, where in (('source = "mocap"', "source"), ('source = "sim-truth"\nrate_hz = 0.5', "rate_hz"),
                         ('source = "sim-truth"\nlatency_ms = 301', "latency_ms"),
                         ('source = "sim-truth"\nnoise_m = -1', "noise_m"), ("rate_hz = 30", "source"),
                         ('source = "sim-truth"\nlag_ms = 3', "lag_ms")):
        with pytest.raises(MissionError, match=f"external_position.{where}"):
            parse_mission(base + "\n[external_position]\n" + extra + "\n")


def _tlog_messages(path):
    log = mavutil.mavlink_connection(str(path))
    out = []
    while True:
        m = log.recv_match()
        if m is None:
            return out
        out.append(m)


def test_fly_refuses_wrong_ekf2_parameters_before_arming(tmp_path, capsys):
    rc = main(["fly", MISSION, "--external-position", "sim-truth", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 1
    # each parameter named with its value and the value needed (the built-in SITL has PX4's stock values)
    for text in ("EKF2_HGT_REF = 1, needed 3", "EKF2_GPS_CTRL = 7, needed 0", "EKF2_BARO_CTRL = 1, needed 0",
                 "EKF2_EVP_NOISE = 0.1, needed 0.01",
                 "--allow-param-change", "nothing was armed"):
        assert text in err, err
    assert "EKF2_EV_CTRL" not in err  # stock 15 has both position bits
    msgs = _tlog_messages(tmp_path / "flight.tlog")
    arming = [m for m in msgs if m.get_type() == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM]
    assert arming == [] and not [m for m in msgs if m.get_type() == "PARAM_SET"]
    assert [m for m in msgs if m.get_type() == "ODOMETRY" and m.get_srcSystem() == 245]  # it forwarded, checking


def test_fly_with_sim_truth_forwards_odometry_at_its_rate_and_restores_the_parameters(tmp_path, capsys):
    rc = main(["fly", MISSION, "--external-position", "sim-truth", "--external-position-rate", "40",
               "--allow-param-change", "--out", str(tmp_path), "--json"])
    summary = json.loads(capsys.readouterr().out)
    assert rc == 0, summary
    ext = summary["external_position"]
    assert ext["source"] == "sim-truth" and ext["rate_hz"] == 40.0 and ext["params_restored"] is True
    msgs = _tlog_messages(tmp_path / "flight.tlog")
    odo = [m for m in msgs if m.get_type() == "ODOMETRY" and m.get_srcSystem() == 245]
    assert len(odo) == ext["poses_sent"]
    # the rate on the bridge's clock (the vehicle's, in lockstep): from before arming to the end
    stamps = [m.time_usec * 1e-6 for m in odo]
    span = stamps[-1] - stamps[0]
    assert (len(odo) - 1) / span == pytest.approx(40.0, rel=0.1)
    assert max(b - a for a, b in zip(stamps, stamps[1:])) < 0.1  # no hole in any wait
    arm = next(i for i, m in enumerate(msgs) if m.get_type() == "COMMAND_LONG"
               and m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and m.param1 == 1)
    first_odo = next(i for i, m in enumerate(msgs) if m is odo[0])
    assert first_odo < arm
    assert all(m.estimator_type == mavlink.MAV_ESTIMATOR_TYPE_VISION and m.frame_id == mavlink.MAV_FRAME_LOCAL_NED
               for m in odo)
    # set before arming, restored after landing: PARAM_SET pairs, the last one to the stock value
    sets = [(m.param_id, m.param_value) for m in msgs if m.get_type() == "PARAM_SET"]
    names = [n for n, _ in sets]
    assert sorted(set(names)) == ["EKF2_BARO_CTRL", "EKF2_EVP_NOISE", "EKF2_GPS_CTRL", "EKF2_HGT_REF"] and len(sets) == 8
    last = {n: v for n, v in sets}
    assert last["EKF2_EVP_NOISE"] == pytest.approx(0.1)
    # the flight on the estimate that followed the poses, judged on the truth
    assert summary["truth"]["final_error_m"] < 0.02 and summary["truth"]["max_deviation_m"] < 0.1


def test_relay_latency_becomes_estimate_error_in_the_built_in_sitl(tmp_path, capsys):
    """The built-in SITL's estimate follows the poses: an 80 ms latency, uncompensated, shows as
    estimate error while the vehicle moves; the seeded noise as its spread."""
    rc = main(["fly", MISSION, "--external-position", "sim-truth", "--external-position-latency-ms", "80",
               "--external-position-noise-m", "0.01", "--allow-param-change", "--out", str(tmp_path), "--json"])
    summary = json.loads(capsys.readouterr().out)
    assert rc == 0, summary
    err = summary["estimate_error"]
    assert err is not None and err["max_m"] > 0.01  # the noise (sigma 1 cm per axis) at least
    assert summary["external_position"]["latency_ms"] == 80.0


def test_sim_truth_on_a_vehicle_without_truth_is_refused():
    from mavquad.link.connection import LinkError
    from mavquad.mission import load_mission
    from mavquad.offboard import Offboard
    from sitl.embedded import embedded_sitl

    server = embedded_sitl(load_mission(MISSION))
    ob = Offboard(transport=server.open_loopback(), lockstep=True, vehicle=server.vehicle.vehicle, truth=False,
                  external_position=ExternalPosition("sim-truth"))
    with pytest.raises(LinkError, match="relays a simulator's ground truth, but the vehicle sent none"):
        with ob:
            pass
    assert not ob.telemetry.armed


@pytest.mark.parametrize("args, text", [
    (["--external-position-rate", "1000", "--external-position", "sim-truth"], "rate must be in [1, 250]"),
    (["--external-position-latency-ms", "20"], "needs --external-position"),
    (["--external-position", "sim-truth", "--external-position-noise-m", "-1"], "noise_m must be in"),
])
def test_bad_external_position_options_are_one_line_errors(tmp_path, capsys, args, text):
    assert main(["fly", MISSION, "--out", str(tmp_path)] + args) == 2
    err = capsys.readouterr().err
    assert text in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err


def test_api_source_from_a_mocap_thread_flies_the_built_in_sitl(tmp_path):
    """A user's own mocap client: a thread hands poses (thesis frame, ENU/FLU) to
    Offboard.send_external_pose; the bridge forwards them as ODOMETRY and the SITL's estimate
    follows them. The 'mocap' here reads the simulator's truth and converts it itself."""
    import threading

    from mavquad.frames import position_ned_to_enu, quaternion_ned_frd_to_enu_flu, velocity_ned_to_enu
    from mavquad.mission import load_mission
    from mavquad.offboard import Offboard
    from mavquad.runner import fly_mission
    from mavquad.tlog import TlogWriter
    from sitl.embedded import embedded_sitl

    mission = load_mission(MISSION)
    server = embedded_sitl(mission)
    params = server.vehicle.autopilot.params
    for name, value in (("EKF2_HGT_REF", 3), ("EKF2_GPS_CTRL", 0), ("EKF2_BARO_CTRL", 0)):
        assert params.set(name, value) is None  # as the lab configured its autopilot
    tlog = TlogWriter(tmp_path / "flight.tlog")
    ob = Offboard(transport=server.open_loopback(), lockstep=True, tlog=tlog, vehicle=server.vehicle.vehicle,
                  rate_hz=mission.controller.rate_hz, trim_streams=True, external_position=ExternalPosition("api"))
    stop = threading.Event()
    handed = [0]

    def mocap():
        last = None
        while not stop.is_set():
            truth = ob.telemetry.truth
            if truth is not None and truth is not last:
                last = truth
                w, x, y, z = quaternion_ned_frd_to_enu_flu(*truth.q_ned_frd)
                ob.send_external_pose(position_ned_to_enu(*truth.position_ned_m), (w, x, y, z),
                                      velocity_ned_to_enu(*truth.velocity_ned_m_s))
                handed[0] += 1
            stop.wait(0.0005)

    thread = threading.Thread(target=mocap, daemon=True)
    thread.start()
    try:
        with ob:
            record = fly_mission(mission, ob, tlog)
    finally:
        stop.set()
        thread.join(5)
        tlog.close()
    assert ob.external.sent > 100 and handed[0] >= ob.external.sent
    assert ob.changed_params == [] and ob.restored_params is None  # nothing needed changing
    assert server.stats["vision_odometry"] == ob.external.sent
    assert math.dist(record.position_m[-1], mission.waypoints[-1].position_m) < 0.05
    odo = [m for m in _tlog_messages(tmp_path / "flight.tlog") if m.get_type() == "ODOMETRY"
           and m.get_srcSystem() == 245]
    assert len(odo) == ob.external.sent


def test_a_late_api_source_is_waited_for_on_the_wall_clock_in_lockstep():
    """A user's mocap thread that hands its first pose 0.5 s (wall) after connect began: in lockstep
    the prestream's second of simulation takes far less wall time than that, so the bridge waits
    for the first pose on the wall clock (API_FIRST_POSE_WAIT_S) instead of finding none."""
    import threading

    from mavquad.frames import position_ned_to_enu, quaternion_ned_frd_to_enu_flu, velocity_ned_to_enu
    from mavquad.mission import load_mission
    from mavquad.offboard import Offboard
    from sitl.embedded import embedded_sitl

    mission = load_mission(MISSION)
    server = embedded_sitl(mission)
    params = server.vehicle.autopilot.params
    for name, value in (("EKF2_HGT_REF", 3), ("EKF2_GPS_CTRL", 0), ("EKF2_BARO_CTRL", 0)):
        assert params.set(name, value) is None
    ob = Offboard(transport=server.open_loopback(), lockstep=True, vehicle=server.vehicle.vehicle,
                  rate_hz=mission.controller.rate_hz, trim_streams=True, external_position=ExternalPosition("api"))
    stop = threading.Event()
    started = time.monotonic()

    def late_mocap():
        stop.wait(0.5)
        last = None
        while not stop.is_set():
            truth = ob.telemetry.truth
            if truth is not None and truth is not last:
                last = truth
                ob.send_external_pose(position_ned_to_enu(*truth.position_ned_m),
                                      quaternion_ned_frd_to_enu_flu(*truth.q_ned_frd),
                                      velocity_ned_to_enu(*truth.velocity_ned_m_s))
            stop.wait(0.0005)

    thread = threading.Thread(target=late_mocap, daemon=True)
    thread.start()
    try:
        with ob:
            assert ob.external.sent > 0 and time.monotonic() - started >= 0.5
    finally:
        stop.set()
        thread.join(5)


def test_abort_in_the_air_hands_back_then_restores_while_still_forwarding(tmp_path, capsys):
    """A safety abort mid-flight (the geofence): Hold, confirmed; then the parameters are restored
    while the poses still go out, and they go on for a moment after (the estimator gets its own
    sources back before they stop)."""
    rc = main(["fly", MISSION, "--external-position", "sim-truth", "--allow-param-change", "--geofence", "0.5",
               "--out", str(tmp_path), "--json"])
    summary = json.loads(capsys.readouterr().out)
    assert rc == 1 and summary["outcome"] == "aborted" and "geofence" in summary["reason"], summary
    assert summary["hand_back"]["mode"] == "HOLD" and summary["hand_back"]["confirmed"] is True
    assert summary["external_position"]["params_restored"] is True
    msgs = _tlog_messages(tmp_path / "flight.tlog")
    last_set = max(i for i, m in enumerate(msgs) if m.get_type() == "PARAM_SET")
    hold = max(i for i, m in enumerate(msgs) if m.get_type() == "COMMAND_LONG" and m.command == 176)
    assert hold < last_set
    after = [m.time_usec for m in msgs[last_set:] if m.get_type() == "ODOMETRY" and m.get_srcSystem() == 245]
    assert len(after) >= 2 and (after[-1] - after[0]) * 1e-6 >= 2.5  # forwarded ~3 s after the restore
    from mavquad.link.param_encoding import wire_to_int32  # PX4 sends int32 byte-wise

    assert [wire_to_int32(m.param_value) for m in msgs if m.get_type() == "PARAM_SET"
            and m.param_id == "EKF2_HGT_REF"] == [3, 1]


def test_engaged_checks():
    from types import SimpleNamespace

    src = ExternalPosition("sim-truth", noise_m=0.1)
    src.last_sent = Pose(0.0, (1.0, 2.0, -1.0), (1.0, 0.0, 0.0, 0.0))
    # PX4: the horizontal estimate on the poses (0.25 m + 3 sigma), the height free (its offset stays)
    assert px4.external_position_engaged(SimpleNamespace(position_ned=(1.3, 2.3, 0.5)), src)
    assert not px4.external_position_engaged(SimpleNamespace(position_ned=(1.6, 2.3, -1.0)), src)
    assert not px4.external_position_engaged(SimpleNamespace(position_ned=None), src)
    # ArduPilot: EKF3's own words
    assert ardupilot.external_position_engaged(
        SimpleNamespace(statustexts=[(6, "EKF3 IMU0 is using external nav data")]), src)
    assert not ardupilot.external_position_engaged(SimpleNamespace(statustexts=[(6, "EKF3 IMU0 is using GPS")]), src)


def test_the_autopilots_own_controller_flies_on_the_relay(tmp_path, capsys):
    """The position interface (PX4's own position controller on the built-in SITL's estimate): the
    forwarder keeps its rate in those steps too."""
    rc = main(["fly", "missions/thesis/autopilot_sitl_waypoint.toml", "--external-position", "sim-truth",
               "--allow-param-change", "--out", str(tmp_path), "--json"])
    summary = json.loads(capsys.readouterr().out)
    assert rc == 0, summary
    odo = [m.time_usec * 1e-6 for m in _tlog_messages(tmp_path / "flight.tlog")
           if m.get_type() == "ODOMETRY" and m.get_srcSystem() == 245]
    assert len(odo) == summary["external_position"]["poses_sent"]
    assert (len(odo) - 1) / (odo[-1] - odo[0]) == pytest.approx(50.0, rel=0.1)
    assert max(b - a for a, b in zip(odo, odo[1:])) < 0.1
    assert summary["truth"]["final_error_m"] < 0.05
