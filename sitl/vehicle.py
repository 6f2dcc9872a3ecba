"""The simulated vehicle behind the SITL: physics + wind + sensors + the PX4-like autopilot.

Pure of I/O: no sockets, no clocks. ``SitlVehicle.advance_to(t)`` integrates the physics at
1 kHz (``sitl/world/physics.py``), runs the autopilot every ``control_period_steps`` physics steps
(250 Hz by default, the rate of PX4's SITL IMU and rate loop) on a state estimate made from
the true state plus seeded sensor noise, and holds its motor commands in between. The
server decides how simulation time relates to the wall clock.

The physics is in the thesis frame (ENU / FLU); the autopilot and MAVLink in NED / FRD. The
conversion is here, through ``mavquad/frames.py`` only.
"""

from __future__ import annotations

import dataclasses
import math
import random
from dataclasses import dataclass
from typing import NamedTuple, Optional

import numpy as np

from mavquad import _jit
from mavquad.frames import (body_rates_flu_to_frd, body_flu_to_frd, geodetic_from_ned, position_enu_to_ned,
                            quaternion_enu_flu_to_ned_frd, quaternion_from_euler, quaternion_multiply,
                            quaternion_normalize, quaternion_rotate, quaternion_conjugate, velocity_enu_to_ned)
from mavquad.vehicle import THESIS_QUADROTOR, QuadrotorParams
from sitl.px4.commander import Autopilot, Estimate, NavState
from sitl.px4.parameters import ParamStore, default_store
from sitl.world.physics import Physics, rest_state
from sitl.world.wind import NoWind, ConstantWind

#: The SITL's default vehicle: the thesis quadrotor with a 20 ms rotor-speed lag (a real ESC
#: and motor; the thesis's ideal actuators are the direct runner's default, not the SITL's).
SITL_QUADROTOR = dataclasses.replace(THESIS_QUADROTOR, motor_time_constant_s=0.02, name="thesis-sitl")

#: PX4 SITL's default home (Zurich, as PX4's gazebo worlds and jMAVSim).
DEFAULT_HOME = (47.397742, 8.545594, 488.0)

#: Home in the local NED frame [m] by default. PX4's local origin is where its estimator started,
#: not the ground (real v1.15.2 SIH boots: HOME_POSITION.z from -0.5 to +1.5 m), so "height = -z"
#: is wrong there and must be wrong here too.
DEFAULT_HOME_LOCAL_NED = (0.0, 0.0, 1.3)
#: Vehicle seconds after boot before arming is accepted (a real SIH boot: about 37 s).
DEFAULT_READY_DELAY_S = 5.0

G_M_S2 = 9.80665


@dataclass(frozen=True)
class SensorNoise:
    """Standard deviations of the estimate the autopilot and the telemetry see (seeded)."""

    position_m: float = 0.0
    velocity_m_s: float = 0.0
    attitude_rad: float = 0.0
    gyro_rad_s: float = 0.0
    accel_m_s2: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        for f in ("position_m", "velocity_m_s", "attitude_rad", "gyro_rad_s", "accel_m_s2"):
            v = getattr(self, f)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"sensor noise {f} must be a finite number >= 0, got {v!r}")
        # frozen: whether any noise is on is known once (the estimate asks at every control step)
        object.__setattr__(self, "_any", any((self.position_m, self.velocity_m_s, self.attitude_rad,
                                              self.gyro_rad_s, self.accel_m_s2)))

    @property
    def any(self) -> bool:
        return self._any


@dataclass(frozen=True)
class EstimatorDrift:
    """A GNSS-aided estimator's position error: per axis a first-order Gauss-Markov process
    (stationary standard deviation ``*_m``, correlation time ``tau_*_s``), exactly discretised at
    the control period, b[k+1] = a b[k] + sigma sqrt(1 - a^2) w[k], a = exp(-dt / tau), with w
    seeded white noise. The estimate the autopilot flies on (and that telemetry reports) is the
    truth plus b; the vehicle follows its estimate, so its true position wanders by -b. Off
    (all zero) by default: the built-in SITL's estimate is the truth unless asked otherwise."""

    horizontal_m: float = 0.0
    vertical_m: float = 0.0
    tau_horizontal_s: float = 2.0
    tau_vertical_s: float = 6.0
    seed: int = 0

    def __post_init__(self) -> None:
        for f in ("horizontal_m", "vertical_m"):
            v = getattr(self, f)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"estimator drift {f} must be a finite number >= 0, got {v!r}")
        for f in ("tau_horizontal_s", "tau_vertical_s"):
            v = getattr(self, f)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"estimator drift {f} must be a positive number, got {v!r}")

    @property
    def any(self) -> bool:
        return self.horizontal_m > 0 or self.vertical_m > 0


#: Fitted to real PX4 v1.15.2 SIH (EKF2 on its simulated GNSS, stock parameters), estimate minus
#: HIL_STATE_QUATERNION's truth in a 20 s PID flight (2026-12-24, docs/results/estimator_drift.md):
#: increments' standard deviation over 1 / 5 / 10 s lags 5 / 7-11 / 6-7 cm horizontally and
#: 8 / 30 / 33 cm vertically, peak to peak 0.27 / 0.33 / 0.86 m (x / y / z) over the flight.
ESTIMATOR_DRIFTS = {
    "none": EstimatorDrift(),
    "px4_sih_gnss": EstimatorDrift(horizontal_m=0.1, vertical_m=0.25, tau_horizontal_s=2.0, tau_vertical_s=5.0),
}


class Telemetry(NamedTuple):
    """A snapshot for the MAVLink streams, in MAVLink's frames and units."""

    t_s: float
    position_ned: tuple
    velocity_ned: tuple
    q_ned_frd: tuple
    rates_frd: tuple
    accel_frd: tuple  # specific force, body FRD [m/s^2] (HIGHRES_IMU)
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    motor_forces_N: tuple


#: Vision poses older than this are no longer fused (EKF2: the aid source times out).
VISION_TIMEOUT_S = 1.0

#: Physics steps of wind tabulated at a time (1 s at 1 kHz).
WIND_TABLE_STEPS = 1000


class SitlVehicle:
    """One simulated PX4-like quadrotor. ``advance_to(t_s)`` moves it forward in time."""

    def __init__(self, vehicle: QuadrotorParams = SITL_QUADROTOR, params: Optional[ParamStore] = None,
                 wind=None, noise: SensorNoise = SensorNoise(), home=DEFAULT_HOME,
                 physics_dt_s: float = 1e-3, control_period_steps: int = 4, ground: bool = True,
                 wind_from_offboard: bool = False, home_local_ned=DEFAULT_HOME_LOCAL_NED,
                 ready_delay_s: float = DEFAULT_READY_DELAY_S,
                 estimator_drift: EstimatorDrift = EstimatorDrift()) -> None:
        """``wind_from_offboard``: no wind until the autopilot first enters OFFBOARD, then the
        wind's clock starts there (a thesis scenario's t = 0 is where its controller takes over;
        ``mavquad fly`` sets it). Otherwise the wind's clock is the simulation's.

        ``home_local_ned``: where home (the vehicle's start on the ground) lies in the local NED
        frame the autopilot and MAVLink use [m]; ``ready_delay_s``: vehicle time from boot until
        arming is accepted (see :meth:`boot`)."""
        self.vehicle = vehicle
        self.wind_from_offboard = bool(wind_from_offboard)
        self.params = params if params is not None else default_store()
        self.wind = wind if wind is not None else NoWind()
        self.noise = noise
        self.home = tuple(float(v) for v in home)
        self.physics = Physics(vehicle, physics_dt_s, saturate=True, ground=ground)
        self.dt_s = physics_dt_s
        self._dt_us = int(round(physics_dt_s * 1e6))
        if abs(self._dt_us - physics_dt_s * 1e6) > 1e-6:
            raise ValueError(f"the physics step must be a whole number of microseconds, got {physics_dt_s!r}")
        self.control_period_steps = int(control_period_steps)
        self.autopilot = Autopilot(vehicle, self.params)
        self.autopilot.home_alt_m = self.home[2]
        self.home_local_ned = (0.0, 0.0, 0.0)
        self._set_boot(home_local_ned, ready_delay_s)
        self._rng = random.Random(noise.seed)
        self.estimator_drift = estimator_drift
        self._drift_rng = random.Random(estimator_drift.seed)  # its own: the sensor noise's sequence stays
        self._drift_ned = (0.0, 0.0, 0.0)
        dt_c = physics_dt_s * self.control_period_steps
        a_h = math.exp(-dt_c / estimator_drift.tau_horizontal_s)
        a_v = math.exp(-dt_c / estimator_drift.tau_vertical_s)
        self._drift_coeffs = (a_h, estimator_drift.horizontal_m * math.sqrt(1.0 - a_h * a_h),
                              a_v, estimator_drift.vertical_m * math.sqrt(1.0 - a_v * a_v))
        self._constant_ext = None
        if isinstance(self.wind, (NoWind, ConstantWind)):
            e = self.wind.external(0.0, None)
            self._constant_ext = np.ascontiguousarray(np.array(e, dtype=float).reshape(7, 1))
        self._ext = np.zeros((7, 1))
        self._wind_table = np.zeros((7, 0))
        self._wind_step0 = 0
        self._zero_ext = np.zeros((7, 1))
        # Load (or compile) the physics kernels now, not on the first step of a realtime run.
        scratch = np.ascontiguousarray(np.array(rest_state(vehicle), dtype=float).reshape(-1, 1))
        self.physics.step_one_n(scratch, 0.0, 0.0, 0.0, 0.0, self._ext, 1)
        self.physics.step_one(scratch, 0.0, 0.0, 0.0, 0.0, self._ext)
        self.physics.step_one_series(scratch, 0.0, 0.0, 0.0, 0.0, np.zeros((7, 1)), 0, 1)
        self.reset()
        warm_kernels()  # and the autopilot's, once per process: see there

    def _set_boot(self, home_local_ned, ready_delay_s: float) -> None:
        home_local_ned = tuple(float(v) for v in home_local_ned)
        if len(home_local_ned) != 3 or not all(math.isfinite(v) and abs(v) <= 1000.0 for v in home_local_ned):
            raise ValueError(f"home in the local frame must be three finite metres (|v| <= 1000), got {home_local_ned!r}")
        if not (isinstance(ready_delay_s, (int, float)) and math.isfinite(ready_delay_s) and 0 <= ready_delay_s <= 600):
            raise ValueError(f"readiness delay must be in [0, 600] s, got {ready_delay_s!r}")
        self.home_local_ned = home_local_ned
        self.autopilot.home_ned = home_local_ned
        self.autopilot.ready_delay_s = float(ready_delay_s)

    def boot(self, home_local_ned=None, ready_delay_s: Optional[float] = None) -> None:
        """Set the boot configuration (what the server's SitlConfig says) before the vehicle runs:
        home in the local frame and the readiness delay; the vehicle is reset to its boot state."""
        home_local_ned = self.home_local_ned if home_local_ned is None else home_local_ned
        ready_delay_s = self.autopilot.ready_delay_s if ready_delay_s is None else ready_delay_s
        if tuple(home_local_ned) == self.home_local_ned and ready_delay_s == self.autopilot.ready_delay_s:
            return
        if self.steps:
            raise ValueError("the boot configuration (home in the local frame, readiness delay) is set "
                             "before the vehicle runs")
        self._set_boot(home_local_ned, ready_delay_s)
        self.reset()

    def reset(self) -> None:
        self.state = np.ascontiguousarray(np.array(rest_state(self.vehicle), dtype=float).reshape(-1, 1))
        self.steps = 0
        self._wind_origin_steps = None if self.wind_from_offboard else 0  # the wind's t = 0, in steps
        self._wind_table = np.zeros((7, 0))
        self.autopilot.reset()
        self._accel_chunk = None  # (v0x, v0y, v0z, n) of the last chunk: see _accel_world
        self._motor_cmd = (0.0, 0.0, 0.0, 0.0)
        self._vision = None  # (pose as fused, true local position then, steps then, z offset): vision_pose
        self.estimate = self._estimate()
        self._motor_cmd = self.autopilot.update(0.0, self.estimate)

    @property
    def t_s(self) -> float:
        return self.steps * self.dt_s

    @property
    def t_us(self) -> int:
        """Simulation time in whole microseconds, exact (no float rounding in timestamps)."""
        return self.steps * self._dt_us

    def truth(self) -> tuple:
        """The true state in the physics' layout (ENU / FLU; see sitl.world.physics.STATE_FIELDS)."""
        return tuple(self.state[:, 0].tolist())

    def advance_to(self, t_s: float) -> None:
        """Integrate up to ``t_s`` (to the nearest physics step), running the autopilot on its grid."""
        dt = self.dt_s
        target = int(round(t_s / dt))
        k = self.control_period_steps
        physics = self.physics
        steps = self.steps
        while steps < target:
            n = min(k - steps % k, target - steps)
            st = self.state
            v0x, v0y, v0z = st[3, 0], st[4, 0], st[5, 0]
            f1, f2, f3, f4 = self._motor_cmd
            if self._wind_origin_steps is None:
                physics.step_one_n(st, f1, f2, f3, f4, self._zero_ext, n)
            elif self._constant_ext is not None:
                physics.step_one_n(st, f1, f2, f3, f4, self._constant_ext, n)
            else:
                k0 = steps - self._wind_step0
                if k0 < 0 or k0 + n > self._wind_table.shape[1]:
                    self._tabulate_wind(n)
                    k0 = 0
                physics.step_one_series(st, f1, f2, f3, f4, self._wind_table, k0, n)
            steps += n
            self.steps = steps
            # the world acceleration over the chunk, for the IMU: computed when asked (telemetry)
            self._accel_chunk = (v0x, v0y, v0z, n)
            if steps % k == 0:
                est = self.estimate = self._estimate()
                self._motor_cmd = self.autopilot.update(steps * dt, est)
                if self._wind_origin_steps is None and self.autopilot.nav_state is NavState.OFFBOARD:
                    self._wind_origin_steps = steps

    @property
    def _accel_world(self) -> tuple:
        """World-frame acceleration over the last integrated chunk (its mean: velocity change / time)."""
        chunk = self._accel_chunk
        if chunk is None:
            return (0.0, 0.0, 0.0)
        v0x, v0y, v0z, n = chunk
        st = self.state
        inv_h = 1.0 / (n * self.dt_s)
        return (float(st[3, 0] - v0x) * inv_h, float(st[4, 0] - v0y) * inv_h, float(st[5, 0] - v0z) * inv_h)

    def _tabulate_wind(self, n: int) -> None:
        """The wind of the next WIND_TABLE_STEPS physics steps (at least ``n``), computed at once:
        every wind model depends on time only (sitl.world.wind), and one vectorised call per
        simulated second costs less than one Python call per 1 ms step."""
        count = max(n, WIND_TABLE_STEPS)
        series = getattr(self.wind, "external_series", None)
        step0 = self.steps - self._wind_origin_steps
        if series is not None:
            table = series(step0, self.dt_s, count)
        else:  # a duck-typed wind with only external()
            table = np.array([tuple(self.wind.external((step0 + k) * self.dt_s, None)) for k in range(count)]).T
        self._wind_table = np.ascontiguousarray(table, dtype=float)
        self._wind_step0 = self.steps

    def _true_local_ned(self) -> tuple:
        s = self.state
        px, py, pz = position_enu_to_ned(float(s[0, 0]), float(s[1, 0]), float(s[2, 0]))
        hx, hy, hz = self.home_local_ned
        return (px + hx, py + hy, pz + hz)

    def vision_pose(self, position_ned) -> None:
        """An external-vision position EKF2 is set to fuse (sitl.mavlink.receiver._on_odometry).
        The estimate then follows it, as real EKF2 v1.15.2 did: horizontally it resets onto the
        poses, its height keeps the offset it had when the poses started; between two poses it moves
        with the vehicle (a perfect IMU), so a pose's noise and latency become the estimate's error."""
        true_now = self._true_local_ned()
        prev = self._vision
        z_offset = prev[3] if prev is not None else true_now[2] - position_ned[2]
        self._vision = (tuple(position_ned), true_now, self.steps, z_offset)

    def _estimate(self) -> Estimate:
        s = self.state.ravel().tolist()  # (17, 1), C-contiguous: its one column
        px, py, pz = position_enu_to_ned(s[0], s[1], s[2])  # the physics' origin is home, on the ground
        hx, hy, hz = self.home_local_ned
        pos = (px + hx, py + hy, pz + hz)  # the local NED frame
        vision = self._vision
        if vision is not None and (self.steps - vision[2]) * self.dt_s > VISION_TIMEOUT_S:
            vision = self._vision = None  # EKF2 stops fusing vision it no longer gets (the GNSS-like estimate again)
        if vision is not None:
            (vn, ve, vd), (tn, te, td), _, dz = vision
            pos = (vn + pos[0] - tn, ve + pos[1] - te, vd + dz + pos[2] - td)
        vel = velocity_enu_to_ned(s[3], s[4], s[5])
        q = quaternion_enu_flu_to_ned_frd(s[6], s[7], s[8], s[9])
        rates = body_rates_flu_to_frd(s[10], s[11], s[12])
        if self.estimator_drift.any and vision is None:  # the GNSS estimate's drift; vision replaces it
            a_h, s_h, a_v, s_v = self._drift_coeffs
            g = self._drift_rng.gauss
            bn, be, bd = self._drift_ned
            bn, be, bd = a_h * bn + s_h * g(0.0, 1.0), a_h * be + s_h * g(0.0, 1.0), a_v * bd + s_v * g(0.0, 1.0)
            self._drift_ned = (bn, be, bd)
            pos = (pos[0] + bn, pos[1] + be, pos[2] + bd)
        n = self.noise
        if n.any:
            g = self._rng.gauss
            pos = tuple(v + g(0.0, n.position_m) for v in pos) if n.position_m else pos
            vel = tuple(v + g(0.0, n.velocity_m_s) for v in vel) if n.velocity_m_s else vel
            rates = tuple(v + g(0.0, n.gyro_rad_s) for v in rates) if n.gyro_rad_s else rates
            if n.attitude_rad:
                dq = quaternion_from_euler(g(0.0, n.attitude_rad), g(0.0, n.attitude_rad), g(0.0, n.attitude_rad))
                q = quaternion_normalize(*quaternion_multiply(q, dq))
        return Estimate(self.steps * self.dt_s, pos, vel, q, rates)

    def _specific_force_frd(self) -> tuple:
        """Specific force = acceleration minus gravity, in the body frame (what an IMU measures),
        without the accelerometer noise."""
        st = self.state
        ax, ay, az = self._accel_world
        fw = (ax, ay, az + self.vehicle.g_m_s2)
        qw, qx, qy, qz = float(st[6, 0]), float(st[7, 0]), float(st[8, 0]), float(st[9, 0])
        f_flu = quaternion_rotate(*quaternion_conjugate(qw, qx, qy, qz), *fw)
        return body_flu_to_frd(*f_flu)

    def telemetry(self) -> Telemetry:
        """What the MAVLink streams report now (the autopilot's estimate, plus IMU and GPS)."""
        v = _TelemetryView(self)  # the fields, computed in one place
        acc = v.accel_frd
        if self.noise.accel_m_s2:
            acc = tuple(a + self._rng.gauss(0.0, self.noise.accel_m_s2) for a in acc)
        return Telemetry(v.t_s, v.position_ned, v.velocity_ned, v.q_ned_frd, v.rates_frd, acc,
                         v.lat_deg, v.lon_deg, v.alt_amsl_m, v.motor_forces_N)

    def telemetry_view(self):
        """:meth:`telemetry` computed field by field as the streams ask (most steps need no IMU or
        GPS); a full :class:`Telemetry` when the accelerometer is noisy (every snapshot draws
        its noise, so the noise sequence stays what it is)."""
        if self.noise.accel_m_s2:
            return self.telemetry()
        return _TelemetryView(self)


_KERNELS_WARM = False


def warm_kernels() -> None:
    """Compile (or load from numba's cache) every kernel the vehicle calls, once per process.

    numba compiles a kernel at its first call. Some first calls come only when the vehicle
    arms (the autopilot's inner loop: attitude, rate control, allocation, land detection, ~2 s
    to compile on a cold cache), so a realtime SITL built on a fresh install would stall its
    stream mid-flight. Here a scratch vehicle flies a few control steps of every kind the
    autopilot has (disarmed, take-off, OFFBOARD attitude, OFFBOARD body rates, OFFBOARD
    position, land), through the same Python entry points a flight uses, so every dispatcher
    has its signatures before the first vehicle is built, hence before any HEARTBEAT.
    :func:`watch_compiles` tells when one compiles afterwards all the same.
    """
    global _KERNELS_WARM
    if _KERNELS_WARM or not _jit.ENABLED:  # plain-Python kernels: nothing to compile
        return
    _KERNELS_WARM = True  # first: the scratch vehicle below is a SitlVehicle too
    from sitl.px4 import commander as ap

    v = SitlVehicle(ready_delay_s=0.0)
    a = v.autopilot
    t = 0.02
    v.advance_to(t)  # disarmed: the land detector alone
    a.command(t, ap.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    a.command(t, ap.mavlink.MAV_CMD_NAV_TAKEOFF, (0.0,) * 6 + (v.home[2] + 2.0,))
    v.advance_to(t := t + 0.05)  # take-off: position control -> the inner loop
    q = (1.0, 0.0, 0.0, 0.0)
    a.set_attitude_target(t, 7, q, (0.0, 0.0, 0.0), 0.6)  # attitude and thrust
    a.set_mode(t, ap.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ap.MAIN_OFFBOARD, 0)
    v.advance_to(t := t + 0.05)
    a.set_attitude_target(t, 128, q, (0.1, 0.0, 0.0), 0.6)  # body rates (attitude ignored)
    v.advance_to(t := t + 0.05)
    a.set_position_target_local_ned(t, ap.mavlink.MAV_FRAME_LOCAL_NED, 0x9F8, (0.0, 0.0, -1.0), (0.0,) * 3,
                                    (0.0,) * 3, 0.0, 0.0)
    v.advance_to(t := t + 0.05)
    a.command(t, ap.mavlink.MAV_CMD_NAV_LAND, (0.0,) * 7)
    v.advance_to(t + 0.05)
    v.telemetry()


def watch_compiles(report) -> None:
    """From now on, ``report(name)`` whenever numba compiles a kernel in this process (a realtime
    SITL's stream stalls for it: :func:`warm_kernels` should have compiled it); nothing
    without numba."""
    if not _jit.ENABLED:
        return
    try:
        from numba.core import event
    except ImportError:
        return

    class _Listener(event.Listener):
        def on_start(self, ev):
            fn = getattr(ev.data.get("dispatcher"), "py_func", None)
            report(f"{fn.__module__}.{fn.__qualname__}" if fn is not None else "?")

        def on_end(self, ev):
            pass

    event.register("numba:compile", _Listener())


class _TelemetryView:
    """The fields of :class:`Telemetry` for one moment, each computed on first use."""

    __slots__ = ("_vehicle", "t_s", "position_ned", "velocity_ned", "q_ned_frd", "rates_frd", "alt_amsl_m",
                 "_accel", "_geo")

    def __init__(self, vehicle: SitlVehicle) -> None:
        est = vehicle.estimate
        self._vehicle = vehicle
        self.t_s = vehicle.t_s
        self.position_ned = est.position_ned
        self.velocity_ned = est.velocity_ned
        self.q_ned_frd = est.q_ned_frd
        self.rates_frd = est.rates_frd
        self.alt_amsl_m = vehicle.home[2] + vehicle.home_local_ned[2] - est.position_ned[2]
        self._accel = None
        self._geo = None

    @property
    def accel_frd(self) -> tuple:
        if self._accel is None:
            self._accel = self._vehicle._specific_force_frd()
        return self._accel

    @property
    def lat_deg(self) -> float:
        return self._geodetic()[0]

    @property
    def lon_deg(self) -> float:
        return self._geodetic()[1]

    def _geodetic(self) -> tuple:
        if self._geo is None:
            v = self._vehicle
            home, (hx, hy, _) = v.home, v.home_local_ned
            self._geo = geodetic_from_ned(self.position_ned[0] - hx, self.position_ned[1] - hy, home[0], home[1])
        return self._geo

    @property
    def motor_forces_N(self) -> tuple:
        return tuple(self._vehicle.state[13:17, 0].tolist())
