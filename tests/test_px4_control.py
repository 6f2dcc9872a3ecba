"""The PX4-like flight-control modules (sitl/px4/: mc_pos_control, mc_att_control, mc_rate_control,
control_allocator, land_detector), closed on the real physics.

Loop as in the SITL: physics at 1 kHz (ENU/FLU), attitude + rate control + allocation + land
detector at 250 Hz, position control at 50 Hz, the state converted to NED/FRD with
mavquad.frames. Vehicle: the thesis quadrotor with a 20 ms motor lag.
"""

from __future__ import annotations

import dataclasses
import math
import re
import time
from pathlib import Path

import numpy as np
import pytest

from mavquad.frames import (body_rates_flu_to_frd, euler_from_quaternion, position_enu_to_ned,
                            quaternion_enu_flu_to_ned_frd, quaternion_multiply, quaternion_rotate,
                            velocity_enu_to_ned)
from mavquad.vehicle import THESIS_QUADROTOR, mixer_wrench
from sitl.px4 import control_allocator, control_math, inner_loop, land_detector, mc_att_control, mc_rate_control
from sitl.px4.control_allocator import ControlAllocator
from sitl.px4.control_math import bodyz_to_attitude, constrain_xy, limit_tilt
from sitl.px4.land_detector import LandDetector
from sitl.px4.mc_att_control import AttitudeControl
from sitl.px4 import mc_pos_control
from sitl.px4.mc_pos_control import PositionControl
from sitl.px4.mc_rate_control import RateControl
from sitl.px4.parameters import CONTROL_PARAMS, default_params
from sitl.world.physics import STATE_FIELDS, External, Physics, hover_state, rest_state

#: the flight-control modules whose parameter reads CONTROL_PARAMS must cover
CONTROL_MODULES = (mc_pos_control, mc_att_control, mc_rate_control, control_allocator, land_detector, control_math,
                   inner_loop)

VEHICLE = dataclasses.replace(THESIS_QUADROTOR, motor_time_constant_s=0.02)
NAN = float("nan")
NAN3 = (NAN, NAN, NAN)
DT_PHYS, ATT_EVERY, POS_EVERY = 1e-3, 4, 20  # 1 kHz, 250 Hz, 50 Hz
# where the state blocks are (ENU position, velocity, FLU->ENU quaternion, FLU rates, motor forces)
IX, IV, IQ, IW, IF = (STATE_FIELDS.index(n) for n in ("x", "vx", "qw", "p", "f1"))


def tilt_deg(q) -> float:
    """Angle between body z and world z [deg]."""
    return math.degrees(math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (q[1] ** 2 + q[2] ** 2)))))


def yaw_of(q) -> float:
    return euler_from_quaternion(*q)[2]


def wrap(a: float) -> float:
    return math.remainder(a, 2.0 * math.pi)


class Loop:
    """The SITL's control loop on the physics, with the setpoint fixed per ``run`` call."""

    def __init__(self, state, params=None, landed=False):
        self.params = default_params() if params is None else params
        self.physics = Physics(VEHICLE, dt_s=DT_PHYS, saturate=True, ground=True)
        self.S = np.array(state, dtype=np.float64).reshape(17, 1)
        self.ext = np.zeros((7, 1))
        self.rate = RateControl(self.params)
        self.att = AttitudeControl(self.params)
        self.pos = PositionControl(self.params)
        self.alloc = ControlAllocator(VEHICLE, self.params)
        self.land = LandDetector(self.params)
        self.land.reset(landed=landed)
        self.landed = landed
        self.saturated = (False, False, False)
        self.forces = tuple(self.S[IF:IF + 4, 0].tolist())
        self.q_sp, self.thrust = None, 0.0
        self.k = 0
        self.t = 0.0
        self.log = []  # (t, pos_ned, vel_ned, q_ned_frd, rates_frd, thrust_norm, landed)

    def estimate(self):
        s = self.S[:, 0].tolist()
        return (position_enu_to_ned(*s[IX:IX + 3]), velocity_enu_to_ned(*s[IV:IV + 3]),
                quaternion_enu_flu_to_ned_frd(*s[IQ:IQ + 4]), body_rates_flu_to_frd(*s[IW:IW + 3]))

    def run(self, duration_s, pos_sp=NAN3, vel_sp=NAN3, acc_sp=NAN3, yaw_sp=NAN, yawspeed_sp=NAN,
            q_sp=None, rates_sp=None, thrust=None, until=None):
        """Fly ``duration_s``: a trajectory setpoint (position control), or an attitude setpoint
        ``q_sp`` / body rates ``rates_sp`` with collective ``thrust``. ``until(loop, est)`` stops early."""
        dt_att, dt_pos = ATT_EVERY * DT_PHYS, POS_EVERY * DT_PHYS
        for _ in range(int(round(duration_s / DT_PHYS))):
            if self.k % ATT_EVERY == 0:
                est = pos, vel, q, rates = self.estimate()
                if until is not None and until(self, est):
                    return True
                if rates_sp is not None:
                    rsp, thr = rates_sp, thrust
                else:
                    if q_sp is None and self.k % POS_EVERY == 0:
                        self.q_sp, self.thrust, _ = self.pos.update(dt_pos, pos, vel, pos_sp, vel_sp, acc_sp, yaw_sp,
                                                                    yawspeed_sp, yaw_of(q))
                    qs, thr = (q_sp, thrust) if q_sp is not None else (self.q_sp, self.thrust)
                    ff = self.pos.yawspeed_sp if q_sp is None else 0.0
                    rsp = self.att.update(q, qs, ff)
                torque = self.rate.update(dt_att, rates, rsp, self.landed, self.saturated)
                self.forces, self.saturated = self.alloc.allocate(thr, torque)
                self.landed = self.land.update(dt_att, True, thr, vel, rates, -pos[2])
                self.log.append((self.t, pos, vel, q, rates, thr, self.landed))
            self.physics.step_one(self.S, *self.forces, self.ext)
            self.k += 1
            self.t += DT_PHYS
        return False

    def series(self, i, j=None, since=0.0):
        rows = [r for r in self.log if r[0] >= since]
        t = np.array([r[0] for r in rows])
        v = np.array([r[i] if j is None else r[i][j] for r in rows], dtype=float)
        return t, v


def settling_time(t, err, band):
    """Time after which |err| stays within band (relative to t[0])."""
    out = np.nonzero(np.abs(err) > band)[0]
    return 0.0 if len(out) == 0 else t[out[-1]] - t[0] + (t[1] - t[0])


# -------------------------------------------------------------------------------------------
# Parameters
# -------------------------------------------------------------------------------------------

REQUIRED = """MC_ROLL_P MC_PITCH_P MC_YAW_P MC_YAW_WEIGHT MC_ROLLRATE_P MC_ROLLRATE_I MC_ROLLRATE_D MC_ROLLRATE_K
MC_PITCHRATE_P MC_PITCHRATE_I MC_PITCHRATE_D MC_PITCHRATE_K MC_YAWRATE_P MC_YAWRATE_I MC_YAWRATE_D MC_YAWRATE_K
MC_RR_INT_LIM MC_PR_INT_LIM MC_YR_INT_LIM MC_ROLLRATE_MAX MC_PITCHRATE_MAX MC_YAWRATE_MAX MPC_XY_P MPC_Z_P
MPC_XY_VEL_P_ACC MPC_XY_VEL_I_ACC MPC_XY_VEL_D_ACC MPC_Z_VEL_P_ACC MPC_Z_VEL_I_ACC MPC_Z_VEL_D_ACC MPC_XY_VEL_MAX
MPC_Z_VEL_MAX_UP MPC_Z_VEL_MAX_DN MPC_TILTMAX_AIR MPC_THR_HOVER MPC_THR_MIN MPC_THR_MAX MPC_LAND_SPEED MPC_TKO_SPEED
LNDMC_Z_VEL_MAX LNDMC_XY_VEL_MAX LNDMC_ROT_MAX LNDMC_TRIG_TIME""".split()


def test_control_params_table():
    for name in REQUIRED:
        assert name in CONTROL_PARAMS, name
    for name, (default, kind, desc) in CONTROL_PARAMS.items():
        assert re.fullmatch(r"[A-Z][A-Z0-9_]{1,15}", name), name  # PX4 names: <= 16 characters
        assert kind in ("float", "int") and isinstance(desc, str) and desc
        assert math.isfinite(default) and default >= 0.0
        if kind == "int":
            assert default == int(default)
    assert CONTROL_PARAMS["MPC_THR_HOVER"][0] == pytest.approx(VEHICLE.hover_thrust_norm)
    # every parameter the module reads is listed
    src = "".join(Path(m.__file__).read_text() for m in CONTROL_MODULES)
    read = set(re.findall(r'p\["([A-Z0-9_]+)"\]', src)) | set(re.findall(r'params\.get\("([A-Z0-9_]+)"', src))
    assert read and read <= set(CONTROL_PARAMS), read - set(CONTROL_PARAMS)


def test_param_change_takes_effect_at_once():
    p = default_params()
    ac = AttitudeControl(p)
    q = (1.0, 0.0, 0.0, 0.0)
    q_sp = (math.cos(0.05), math.sin(0.05), 0.0, 0.0)  # 0.1 rad roll
    r1 = ac.update(q, q_sp)
    p["MC_ROLL_P"] *= 2.0
    r2 = ac.update(q, q_sp)
    assert r2[0] == pytest.approx(2.0 * r1[0])


# -------------------------------------------------------------------------------------------
# Pieces
# -------------------------------------------------------------------------------------------


def test_bodyz_to_attitude_and_limit_tilt():
    for yaw in (0.0, 0.7, -2.5, math.pi):
        q = bodyz_to_attitude((0.0, 0.0, 1.0), yaw)
        assert tilt_deg(q) == pytest.approx(0.0, abs=1e-9)
        assert wrap(yaw_of(q) - yaw) == pytest.approx(0.0, abs=1e-9)
    # body z along a tilted direction (north tilt: the thrust points up and north -> nose down)
    bz = (-math.sin(0.3), 0.0, math.cos(0.3))
    q = bodyz_to_attitude(bz, 0.0)
    assert quaternion_rotate(*q, 0.0, 0.0, 1.0) == pytest.approx(bz, abs=1e-12)
    assert euler_from_quaternion(*q)[1] == pytest.approx(-0.3, abs=1e-12)  # pitch down to go north
    assert tilt_deg(bodyz_to_attitude((0.0, 0.0, 0.0), 0.0)) == 0.0  # zero vector -> level
    v = limit_tilt((math.sin(1.0), 0.0, math.cos(1.0)), (0.0, 0.0, 1.0), 0.5)
    assert v == pytest.approx((math.sin(0.5), 0.0, math.cos(0.5)))
    assert limit_tilt((0.1, 0.0, math.sqrt(0.99)), (0.0, 0.0, 1.0), 0.5) == (0.1, 0.0, math.sqrt(0.99))
    # constrainXY: the first vector has priority
    assert constrain_xy(3.0, 0.0, 0.0, 4.0, 10.0) == pytest.approx((3.0, 4.0))
    assert constrain_xy(12.0, 0.0, 0.0, 4.0, 10.0) == pytest.approx((10.0, 0.0))
    x, y = constrain_xy(6.0, 0.0, 0.0, 10.0, 10.0)
    assert (x, y) == pytest.approx((6.0, 8.0))


def test_allocator_normalization_signs_and_saturation():
    al = ControlAllocator(VEHICLE)
    fmax = VEHICLE.motor_force_max_N
    l, c = VEHICLE.arm_length_m, VEHICLE.yaw_moment_ratio_m
    f, sat = al.allocate(0.5, (0.0, 0.0, 0.0))
    assert f == pytest.approx((VEHICLE.hover_force_per_motor_N,) * 4) and sat == (False, False, False)
    # roll 1 at hover: left motor (4) full, right motor (2) off; FRD roll right-side-down
    f, sat = al.allocate(0.5, (1.0, 0.0, 0.0))
    assert f == pytest.approx((0.5 * fmax, 0.0, 0.5 * fmax, fmax)) and sat == (False, False, False)
    thrust, u_phi, u_theta, u_psi = mixer_wrench(l, c, *f)
    assert (thrust, u_phi, u_theta, u_psi) == pytest.approx((2.0 * fmax, l * fmax, 0.0, 0.0), abs=1e-12)
    # FRD pitch up -> front motor (1) up; FRD yaw clockwise (seen from above) -> CCW motors 1, 3 up
    f, _ = al.allocate(0.5, (0.0, 0.5, 0.0))
    assert f[0] > f[2] and f[1] == pytest.approx(f[3])
    f, _ = al.allocate(0.5, (0.0, 0.0, 0.5))
    assert f[0] == pytest.approx(f[2]) and f[1] == pytest.approx(f[3]) and f[0] > f[1]
    assert mixer_wrench(l, c, *f)[3] == pytest.approx(-0.5 * 2.0 * c * fmax)  # FLU yaw = -FRD yaw
    # full thrust + roll: the collective is reduced, roll authority kept
    f, sat = al.allocate(1.0, (0.4, 0.0, 0.0))
    assert al.allocated_torque_norm[0] == pytest.approx(0.4) and not sat[0]
    assert al.allocated_thrust_norm < 1.0 and max(f) <= fmax
    # near-zero thrust + roll (air-mode): the collective is raised, roll kept
    f, sat = al.allocate(0.05, (0.3, 0.0, 0.0))
    assert al.allocated_torque_norm[0] == pytest.approx(0.3) and min(f) >= 0.0 and not sat[0]
    # air-mode off (PX4 default): roll reduced instead
    al0 = ControlAllocator(VEHICLE, dict(MC_AIRMODE=0))
    f, sat = al0.allocate(0.05, (0.3, 0.0, 0.0))
    assert sat[0] and 0.0 < al0.allocated_torque_norm[0] < 0.3 and al0.allocated_thrust_norm <= 0.05 + 1e-12
    # yaw gives way to roll/pitch
    f, sat = al.allocate(0.9, (0.5, 0.0, 1.0))
    assert al.allocated_torque_norm[0] > 0.45 and sat[2]
    assert abs(al.unallocated_torque_norm[2]) > 5.0 * abs(al.unallocated_torque_norm[0])
    for t in np.linspace(-0.5, 1.5, 9):
        for tq in ((2.0, -2.0, 1.0), (-1.0, 1.0, -1.0), (0.3, 0.2, -0.1), (NAN, 0.0, 0.0)):
            f, sat = al.allocate(float(t), tq)
            assert all(0.0 <= v <= fmax for v in f)


def test_rate_control_integrator_landed_limits_and_antiwindup():
    p = default_params()
    rc = RateControl(p)
    for _ in range(500):
        rc.update(0.004, (0.0, 0.0, 0.0), (0.5, 0.0, 0.0), landed=True)
    assert rc.integral == (0.0, 0.0, 0.0)  # frozen while landed
    for _ in range(2000):
        rc.update(0.004, (0.0, 0.0, 0.0), (0.1, -0.1, 0.1), landed=False)
    assert rc.integral == pytest.approx((p["MC_RR_INT_LIM"], -p["MC_PR_INT_LIM"], p["MC_YR_INT_LIM"]))
    rc.reset()
    for _ in range(100):
        rc.update(0.004, (0.0, 0.0, 0.0), (0.0, 0.0, 0.2), landed=False, saturated=(False, False, True))
    assert rc.integral[2] == 0.0  # saturated in the direction of the error: no wind-up
    u = rc.update(0.004, (0.0, 0.0, 0.0), (5.0, -5.0, 0.0), landed=False)
    assert u[0] == 1.0 and u[1] == -1.0 and rc.integral[:2] == (0.0, 0.0)  # output clip: no wind-up
    # D acts on the measured rate derivative only: a setpoint jump has no derivative kick
    rc = RateControl(p)
    rc.update(0.004, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), False)
    u = rc.update(0.004, (0.0, 0.0, 0.0), (0.2, 0.0, 0.0), False)
    assert u[0] == pytest.approx(p["MC_ROLLRATE_K"] * p["MC_ROLLRATE_P"] * 0.2)
    u = RateControl(p).update(0.004, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), False)
    assert u == (0.0, 0.0, 0.0)


def test_attitude_control_gains_yaw_weight_limits_and_feedforward():
    p = default_params()
    ac = AttitudeControl(p)
    q = bodyz_to_attitude((0.0, 0.0, 1.0), 0.4)
    assert ac.update(q, q) == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    assert ac.update(q, (-q[0], -q[1], -q[2], -q[3])) == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    e = 0.02
    roll = quaternion_multiply(q, (math.cos(e / 2), math.sin(e / 2), 0.0, 0.0))
    assert ac.update(q, roll) == pytest.approx((p["MC_ROLL_P"] * e, 0.0, 0.0), rel=1e-3, abs=1e-9)
    yaw = quaternion_multiply((math.cos(e / 2), 0.0, 0.0, math.sin(e / 2)), q)
    assert ac.update(q, yaw) == pytest.approx((0.0, 0.0, p["MC_YAW_P"] * e), rel=1e-3, abs=1e-9)
    big = quaternion_multiply(q, (math.cos(0.5), math.sin(0.5), 0.0, 0.0))
    assert ac.update(q, big)[0] == pytest.approx(math.radians(p["MC_ROLLRATE_MAX"]))
    # a large yaw error is reduced in priority: less yaw rate than a full-weight controller
    yaw_big = quaternion_multiply((math.cos(1.0), 0.0, 0.0, math.sin(1.0)), q)
    p["MC_YAWRATE_MAX"] = 1e4
    rz = ac.update(q, yaw_big)[2]
    assert 0.0 < rz < p["MC_YAW_P"] * 2.0
    # yaw feed-forward about world z: level vehicle -> body z rate (FRD z down: yaw right positive)
    assert ac.update(q, q, 0.3) == pytest.approx((0.0, 0.0, 0.3), abs=1e-12)
    assert ac.update(q, (0.0, 0.0, 0.0, 0.0)) == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)  # invalid sp: hold


def test_position_control_nan_handling_and_failsafe():
    p = default_params()
    pc = PositionControl(p)
    # hover setpoint at the current position: level, hover thrust, yaw held (NaN yaw_sp)
    q, thr, vec = pc.update(0.02, (1.0, 2.0, -3.0), (0.0, 0.0, 0.0), (1.0, 2.0, -3.0), NAN3, NAN3, NAN, NAN, 0.8)
    assert thr == pytest.approx(p["MPC_THR_HOVER"]) and vec[:2] == (0.0, 0.0)
    assert tilt_deg(q) == pytest.approx(0.0, abs=1e-9) and yaw_of(q) == pytest.approx(0.8)
    assert pc.valid and pc.yawspeed_sp == 0.0
    # velocity only: no position term; the xy velocity is limited to MPC_XY_VEL_MAX
    pc.reset()
    pc.update(0.02, (100.0, 0.0, -3.0), (0.0, 0.0, 0.0), NAN3, (20.0, 0.0, 0.0), NAN3, 0.0)
    assert pc.vel_sp == pytest.approx((p["MPC_XY_VEL_MAX"], 0.0, 0.0))
    # position xy + vertical velocity (a landing setpoint); the vertical speed limit
    pc.update(0.02, (0.0, 0.0, -3.0), (0.0, 0.0, 0.0), (1.0, 0.0, NAN), (NAN, NAN, 5.0), NAN3, 0.0)
    assert pc.vel_sp == pytest.approx((p["MPC_XY_P"], 0.0, p["MPC_Z_VEL_MAX_DN"]))
    # position + velocity feed-forward add
    pc.update(0.02, (0.0, 0.0, -3.0), (0.0, 0.0, 0.0), (1.0, 0.0, -3.0), (0.5, 0.0, 0.0), NAN3, 0.0)
    assert pc.vel_sp == pytest.approx((p["MPC_XY_P"] + 0.5, 0.0, 0.0))
    # acceleration only (feed-forward as the command): level thrust scaled by hover/g
    pc.reset()
    q, thr, vec = pc.update(0.02, (0.0, 0.0, -3.0), (0.0, 0.0, 0.0), NAN3, NAN3, (0.0, 0.0, -2.0), 0.0)
    assert vec == pytest.approx((0.0, 0.0, -p["MPC_THR_HOVER"] * (1.0 + 2.0 / mc_pos_control.CONSTANTS_ONE_G)))
    # tilt limit and thrust limits
    q, thr, vec = pc.update(0.02, (0.0, 0.0, -3.0), (0.0, 0.0, 0.0), NAN3, NAN3, (50.0, 0.0, 0.0), 0.0)
    assert tilt_deg(q) == pytest.approx(p["MPC_TILTMAX_AIR"]) and thr <= p["MPC_THR_MAX"] + 1e-12
    q, thr, vec = pc.update(0.02, (0.0, 0.0, -3.0), (0.0, 0.0, 0.0), NAN3, NAN3, (0.0, 0.0, 30.0), 0.0)
    assert thr == pytest.approx(p["MPC_THR_MIN"])
    # an uncontrolled axis is invalid: failsafe (stop) and valid False
    pc.reset()
    q, thr, vec = pc.update(0.02, (0.0, 0.0, -3.0), (1.0, 0.0, 0.0), (0.0, 0.0, NAN), NAN3, NAN3, 0.0)
    assert not pc.valid and pc.vel_sp == (0.0, 0.0, 0.0) and all(math.isfinite(v) for v in (*q, thr, *vec))
    # half an xy pair is invalid too
    pc.update(0.02, (0.0, 0.0, -3.0), (0.0, 0.0, 0.0), (0.0, NAN, -3.0), NAN3, NAN3, 0.0)
    assert not pc.valid


def test_hover_thrust_change_keeps_thrust_continuous():
    p = default_params()
    pc = PositionControl(p)
    args = (0.02, (0.0, 0.0, -3.0), (0.0, 0.0, 0.3), (0.0, 0.0, -3.0), NAN3, NAN3, 0.0)
    for _ in range(50):
        pc.update(*args)
    thr0 = pc.update(*args)[1]
    p["MPC_THR_HOVER"] = 0.6
    thr1 = pc.update(*args)[1]
    assert thr1 == pytest.approx(thr0, abs=2e-3)


def test_land_detector_logic():
    p = default_params()
    ld = LandDetector(p)
    ld.reset(landed=False)
    dt = 0.004
    trig = p["LNDMC_TRIG_TIME"]
    t = 0.0
    # armed on the ground, low thrust, still: landed after LNDMC_TRIG_TIME, not before
    while not ld.update(dt, True, 0.1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0):
        t += dt
        assert t < 2.0 * trig
    assert trig - 2 * dt <= t <= trig + 4 * dt
    assert ld.landed and ld.maybe_landed and ld.ground_contact
    # thrust up for take-off: not landed at once
    assert not ld.update(dt, True, 0.4, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0)
    # hovering: never landed; moving, rotating, or high above ground: never landed
    for thrust, vel, rates, h in ((0.5, (0, 0, 0), (0, 0, 0), 0.0), (0.1, (0, 0, 1.0), (0, 0, 0), 0.0),
                                  (0.1, (2.0, 0, 0), (0, 0, 0), 0.0), (0.1, (0, 0, 0), (1.0, 0, 0), 0.0),
                                  (0.1, (0, 0, 0), (0, 0, 0), 5.0)):
        ld.reset(landed=False)
        for _ in range(int(3 * trig / dt)):
            assert not ld.update(dt, True, thrust, vel, rates, h)
    # disarmed: landed (after the hysteresis)
    ld.reset(landed=False)
    for _ in range(int(1.1 * trig / dt)):
        ld.update(dt, False, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0)
    assert ld.landed


# -------------------------------------------------------------------------------------------
# Closed loop on the physics
# -------------------------------------------------------------------------------------------


def test_hover_holds_and_thrust_is_hover_thrust():
    loop = Loop(hover_state(VEHICLE, x=3.0, y=-2.0, z=10.0, yaw_rad=0.5))
    pos0, _, q0, _ = loop.estimate()
    loop.run(5.0, pos_sp=pos0)
    pos, vel, q, _ = loop.estimate()
    drift = math.dist(pos, pos0)
    _, thr = loop.series(5, since=1.0)
    print(f"hover: drift {drift * 100:.3f} cm, thrust {thr.mean():.4f}")
    assert drift < 0.02
    assert max(math.dist(r[1], pos0) for r in loop.log) < 0.02
    assert np.all(np.abs(thr - loop.params["MPC_THR_HOVER"]) < 0.01)
    assert abs(wrap(yaw_of(q) - yaw_of(q0))) < math.radians(0.5)
    assert not any(r[6] for r in loop.log)  # never detected landed while hovering


def test_hover_rejects_constant_disturbance():
    """Wind force and torques (External, ENU/FLU) are taken out by the velocity and rate integrators.

    With PX4's structure (position P, velocity PI) a constant force leaves a slow closed-loop mode,
    s ~ -Kp*Ki / (Kp*Kvp + Ki) = -0.14 /s with the defaults: the offset decays over ~7 s.
    """
    loop = Loop(hover_state(VEHICLE, z=10.0))
    pos0, *_ = loop.estimate()
    ext = dict(fx_world_N=0.5, fy_world_N=-0.3, tx_body_Nm=0.02, ty_body_Nm=-0.01, tz_body_Nm=0.01)
    for name, v in ext.items():
        loop.ext[External._fields.index(name), 0] = v
    loop.run(8.0, pos_sp=pos0)
    _, _, _, rates = loop.estimate()
    err = math.dist(loop.estimate()[0], pos0)
    peak = max(math.dist(r[1], pos0) for r in loop.log)
    print(f"disturbed hover: peak excursion {peak * 100:.1f} cm, final error {err * 100:.2f} cm, "
          f"rate integrals {tuple(round(v, 4) for v in loop.rate.integral)}")
    assert peak < 0.3 and err < 0.5 * peak and err < 0.1
    assert max(abs(v) for v in rates) < 0.01


@pytest.mark.parametrize("axis,step", [(0, 1.0), (1, 1.0), (2, 1.0), (2, -1.0), (0, -1.0)],
                         ids=["north", "east", "down", "up", "south"])
def test_position_step(axis, step):
    loop = Loop(hover_state(VEHICLE, z=10.0))
    pos0, *_ = loop.estimate()
    sp = list(pos0)
    sp[axis] += step
    loop.run(7.0, pos_sp=tuple(sp))
    t, x = loop.series(1, axis)
    resp = (x - pos0[axis]) / step
    ts = settling_time(t, (resp - 1.0) * step, 0.05)
    overshoot = resp.max() - 1.0
    others = max(abs(r[1][i] - pos0[i]) for r in loop.log for i in range(3) if i != axis)
    print(f"step {'NED'[axis]} {step:+.0f} m: settles (5 cm) in {ts:.2f} s, overshoot {overshoot * 100:.1f} %, "
          f"cross-axis {others * 100:.1f} cm")
    assert ts < 6.0
    assert overshoot < 0.20
    assert abs(resp[-1] - 1.0) * abs(step) < 0.02
    assert others < 0.1


def test_attitude_step_roll_10deg():
    loop = Loop(hover_state(VEHICLE, z=10.0))
    _, _, q0, _ = loop.estimate()
    e = math.radians(10.0)
    q_sp = quaternion_multiply(q0, (math.cos(e / 2), math.sin(e / 2), 0.0, 0.0))
    loop.run(1.0, q_sp=q_sp, thrust=0.5)
    t, _ = loop.series(0)
    err = np.array([2.0 * math.degrees(math.acos(min(1.0, abs(quaternion_multiply((r[3][0], -r[3][1], -r[3][2],
                                                                                     -r[3][3]), q_sp)[0]))))
                    for r in loop.log])
    roll = np.array([math.degrees(euler_from_quaternion(*r[3])[0]) for r in loop.log])
    ts = settling_time(t, err, 1.0)
    print(f"roll 10 deg: within 1 deg after {ts:.3f} s, peak {roll.max():.2f} deg, final error {err[-1]:.3f} deg")
    assert ts < 0.5
    assert roll.max() < 11.5


@pytest.mark.parametrize("axis,rate", [(0, 1.0), (1, -1.0), (2, 0.5)], ids=["roll", "pitch", "yaw"])
def test_body_rate_setpoint_tracked(axis, rate):
    loop = Loop(hover_state(VEHICLE, z=10.0))
    rs = [0.0, 0.0, 0.0]
    rs[axis] = rate
    loop.run(0.5, rates_sp=tuple(rs), thrust=0.5)
    t, w = loop.series(4, axis)
    ts = settling_time(t, w - rate, 0.1 * abs(rate))
    print(f"rate step {'pqr'[axis]} {rate:+.1f} rad/s: within 10 % after {ts:.3f} s, "
          f"peak {w.max() if rate > 0 else w.min():+.3f}, final {w[-1]:+.3f}")
    assert ts < (0.15 if axis < 2 else 0.3)
    assert abs(w[-1] - rate) < 0.05 * abs(rate)
    for j in range(3):
        if j != axis:
            assert np.max(np.abs(loop.series(4, j)[1])) < 0.1 * abs(rate)


def test_yaw_step_90deg_settles():
    loop = Loop(hover_state(VEHICLE, z=10.0))
    pos0, _, q0, _ = loop.estimate()
    yaw_sp = wrap(yaw_of(q0) + math.radians(90.0))
    loop.run(4.0, pos_sp=pos0, yaw_sp=yaw_sp)
    t = np.array([r[0] for r in loop.log])
    err = np.degrees([wrap(yaw_of(r[3]) - yaw_sp) for r in loop.log])
    ts = settling_time(t, err, 2.0)
    overshoot = max(0.0, err.max())  # the error starts at -90
    drift = max(math.dist(r[1], pos0) for r in loop.log)
    print(f"yaw 90 deg: within 2 deg after {ts:.2f} s, overshoot {overshoot:.2f} deg, final {err[-1]:.3f} deg, "
          f"position drift {drift * 100:.1f} cm")
    assert ts < 3.0
    assert abs(err[-1]) < 0.5
    assert overshoot < 9.0
    assert drift < 0.1


def test_tilt_limit_respected_on_10m_step():
    loop = Loop(hover_state(VEHICLE, z=10.0))
    pos0, *_ = loop.estimate()
    sp = (pos0[0] + 10.0, pos0[1], pos0[2])
    loop.run(3.0, pos_sp=sp)
    tilt = [tilt_deg(r[3]) for r in loop.log]
    lim = loop.params["MPC_TILTMAX_AIR"]
    # PARAM_SET in flight: a lower tilt limit applies at once
    loop.params["MPC_TILTMAX_AIR"] = 20.0
    n0 = len(loop.log)
    loop.run(3.0, pos_sp=(sp[0] + 10.0, sp[1], sp[2]))
    tilt2 = [tilt_deg(r[3]) for r in loop.log[n0 + 125:]]  # after 0.5 s of transient
    alt = max(abs(r[1][2] - pos0[2]) for r in loop.log)
    print(f"10 m step: max tilt {max(tilt):.2f} deg (limit {lim:.0f}); after MPC_TILTMAX_AIR=20: "
          f"{max(tilt2):.2f} deg; altitude deviation {alt * 100:.1f} cm")
    assert lim - 5.0 < max(tilt) < lim + 1.5  # the limit is reached and respected
    assert 15.0 < max(tilt2) < 21.0
    assert alt < 0.5


def test_takeoff_from_ground_with_velocity_setpoint():
    loop = Loop(rest_state(VEHICLE), landed=True)
    assert loop.estimate()[0][2] == 0.0
    v_up = loop.params["MPC_TKO_SPEED"]
    reached = loop.run(6.0, vel_sp=(0.0, 0.0, -v_up), until=lambda lp, est: est[0][2] <= -2.5)
    assert reached
    t_reach = loop.t
    _, vz = loop.series(2, 2, since=t_reach - 1.0)
    assert np.all(np.abs(vz + v_up) < 0.15)  # climbing at MPC_TKO_SPEED
    assert not loop.landed
    # then hold 2.5 m
    hold = loop.estimate()[0]
    hold = (hold[0], hold[1], -2.5)
    loop.run(3.0, pos_sp=hold)
    pos = loop.estimate()[0]
    horiz = max(math.hypot(r[1][0], r[1][1]) for r in loop.log)
    print(f"take-off: 2.5 m reached after {t_reach:.2f} s, then holds at {-pos[2]:.3f} m, "
          f"horizontal drift {horiz * 100:.2f} cm")
    assert abs(pos[2] + 2.5) < 0.05 and horiz < 0.05
    t_off = next(r[0] for r in loop.log if not r[6])
    assert t_off < 1.0  # take-off detected as the thrust came up


def test_landing_is_detected():
    loop = Loop(hover_state(VEHICLE, z=1.0))
    pos0, *_ = loop.estimate()
    v = loop.params["MPC_LAND_SPEED"]
    landed = loop.run(8.0, pos_sp=(pos0[0], pos0[1], NAN), vel_sp=(NAN, NAN, v), until=lambda lp, est: lp.landed)
    assert landed
    touchdown = next(r[0] for r in loop.log if r[1][2] >= 0.0)
    low = next(r[0] for r in loop.log
               if r[0] > touchdown and r[5] <= loop.params["MPC_THR_MIN"]
               + 0.1 * (loop.params["MPC_THR_HOVER"] - loop.params["MPC_THR_MIN"]))
    print(f"landing: touchdown at {touchdown:.2f} s, minimal thrust at {low:.2f} s, landed at {loop.t:.2f} s")
    assert not any(r[6] for r in loop.log if r[0] < touchdown)
    assert loop.t - touchdown < 3.0 + loop.params["LNDMC_TRIG_TIME"]
    assert loop.t - touchdown >= loop.params["LNDMC_TRIG_TIME"] * 0.9


def test_velocity_only_setpoint():
    """trajectory_setpoint with NaN position: velocity control with feed-forward only."""
    loop = Loop(hover_state(VEHICLE, z=10.0))
    pos0, *_ = loop.estimate()
    loop.run(4.0, vel_sp=(1.0, -0.5, 0.0))
    pos, vel, _, _ = loop.estimate()
    t, vx = loop.series(2, 0)
    print(f"velocity-only: v = {tuple(round(v, 3) for v in vel)}, peak vx {vx.max():.3f}, "
          f"altitude change {(pos[2] - pos0[2]) * 100:.1f} cm")
    # a velocity step through the PI loop: ~6 % overshoot, decaying with MPC_XY_VEL_P/I_ACC
    assert vel == pytest.approx((1.0, -0.5, 0.0), abs=0.07)
    assert vx.max() < 1.1 and abs(vx[-1] - 1.0) < abs(vx.max() - 1.0)
    assert abs(pos[2] - pos0[2]) < 0.1
    # position xy held + vertical velocity (NaN z position), as a landing setpoint
    loop2 = Loop(hover_state(VEHICLE, z=10.0))
    pos0, *_ = loop2.estimate()
    loop2.run(3.0, pos_sp=(pos0[0], pos0[1], NAN), vel_sp=(NAN, NAN, 0.5))
    pos, vel, _, _ = loop2.estimate()
    assert vel[2] == pytest.approx(0.5, abs=0.05) and math.hypot(pos[0] - pos0[0], pos[1] - pos0[1]) < 0.02


# -------------------------------------------------------------------------------------------
# Cost (printed, never asserted)
# -------------------------------------------------------------------------------------------


def test_print_update_cost():
    p = default_params()
    rc, ac, pc = RateControl(p), AttitudeControl(p), PositionControl(p)
    al, ld = ControlAllocator(VEHICLE, p), LandDetector(p)
    q = bodyz_to_attitude((0.05, -0.03, 1.0), 0.3)
    q_sp = bodyz_to_attitude((-0.02, 0.06, 1.0), 0.5)
    calls = {
        "RateControl.update": lambda: rc.update(0.004, (0.1, -0.2, 0.05), (0.3, 0.1, -0.1), False),
        "AttitudeControl.update": lambda: ac.update(q, q_sp, 0.1),
        "PositionControl.update": lambda: pc.update(0.02, (1.0, 2.0, -3.0), (0.1, 0.2, -0.1), (2.0, 2.0, -4.0),
                                                    NAN3, NAN3, 0.3, NAN, 0.2),
        "ControlAllocator.allocate": lambda: al.allocate(0.55, (0.2, -0.1, 0.3)),
        "ControlAllocator.allocate (saturated)": lambda: al.allocate(0.95, (0.6, -0.1, 0.3)),
        "LandDetector.update": lambda: ld.update(0.004, True, 0.5, (0.1, 0.0, 0.0), (0.0, 0.0, 0.0), 5.0),
    }
    n = 2000
    for name, f in calls.items():
        best = math.inf
        for _ in range(3):
            t0 = time.perf_counter()
            for _ in range(n):
                f()
            best = min(best, (time.perf_counter() - t0) / n)
        print(f"{name}: {best * 1e6:.2f} us/call")
