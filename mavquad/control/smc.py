"""Classical sliding-mode controller: the baseline of the thesis's Chapter 4 (spec §3.1).

Position part: laws (C1)–(C3) on the surfaces (C8) give desired accelerations ``ux, uy``
and the thrust ``u``; ``ux, uy`` are mapped to desired roll and pitch by the exact
inversion (C10). Attitude part: laws (C4)–(C6) give angular-acceleration commands, turned
into body torques by (C9). Errors are reference minus actual (C7); the surfaces have the
"actual minus reference" orientation (C8) that makes the printed ``-k sign(S)`` terms
stabilising (spec A-4). The switching function is ``sat(s) = s / (|s| + eta)`` (spec
§4.7); ``eta = 0`` is ``sign(s)``. Desired-angle rates come from a first-order dirty
derivative of the desired angles (spec A-6), desired angular accelerations are 0.

Torque and thrust limits [ADD, spec §2.7, A-3], active only when the controller is given
``thrust_max_N`` (saturating motors): the thrust is kept within ``[r, 1 - r] * thrust_max_N``
(``r`` = ``thrust_reserve_fraction``) and each torque (C9) is clipped to what the motors can
produce at that thrust (every allocated force (M3) within ``[0, F_max]``, the yaw torque
first and to a ``yaw_margin_fraction`` share of the margin), as in the HOSMC's anti-windup.
Without them the sat-bounded but large torques of (C4)–(C6) (``k_att`` times the inertia:
1.2 N m in yaw against at most 0.26 N m the motors give) clip the motors, the collective
thrust is lost with them and the vehicle falls (measured: ``mavquad fly`` of D1-0 over the
``rates`` interface, docs/design1.md "Through MAVLink"). With ideal actuators (the thesis,
the default) nothing is clipped.

Gains default to spec §10.2. Works on one vehicle (floats) or a batch (numpy arrays of
shape (N,)); pure: no I/O, no clocks (time comes in as ``t``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Optional

import numpy as np


from mavquad._jit import jitable
from mavquad._xp import backend
from mavquad.control.types import AttitudeTarget, Reference, State, Wrench
from mavquad.frames import euler_from_quaternion, euler_rates_from_body_rates, quaternion_from_euler
from mavquad.vehicle import QuadrotorParams


def check_gains(obj, what: str) -> None:
    """Every field of a gains dataclass: non-negative finite number(s), 1 or 3 of them."""
    for f in fields(obj):
        v = getattr(obj, f.name)
        vals = v if isinstance(v, tuple) else (v,)
        if len(vals) not in (1, 3) or not all(isinstance(a, (int, float)) and not isinstance(a, bool)
                                              and math.isfinite(a) and a >= 0 for a in vals):
            raise ValueError(f"{what} gain {f.name} must be non-negative finite number(s), got {v!r}")


def triple(v) -> tuple:
    """A per-channel gain from one number, a 1-tuple or a 3-tuple."""
    if isinstance(v, tuple):
        return tuple(float(a) for a in v) if len(v) == 3 else (float(v[0]),) * 3
    return (float(v),) * 3


@jitable
def switch(s, eta: float, xp):
    """The switching function: ``sat(s) = s / (|s| + eta)`` (spec §4.7), ``sign(s)`` for eta = 0."""
    if eta > 0.0:
        return s / (xp.fabs(s) + eta)
    return xp.sign(s)


@dataclass(frozen=True)
class SMCGains:
    """Spec §10.2. Position channels per axis (x, y, z); attitude per (phi, theta, psi).

    ``lambda_pos`` = (lambda1, lambda2, lambda3) [1/s], ``k_pos`` = (k1, k2, k3) [m/s^2];
    ``lambda_att`` = (lambda6, lambda5, lambda4) [1/s], ``k_att`` = (k6, k5, k4) [rad/s^2]
    (the thesis numbers the channels x, y, z, psi, theta, phi). ``eta_*``: the sat
    boundary layer of each surface [m/s or rad/s]; 0 selects sign().
    """

    lambda_pos: tuple = (2.0, 2.0, 2.0)
    k_pos: tuple = (4.0, 4.0, 4.0)
    eta_pos: tuple = (0.2, 0.2, 0.2)
    lambda_att: tuple = (20.0, 20.0, 10.0)
    k_att: tuple = (40.0, 40.0, 20.0)
    eta_att: tuple = (0.2, 0.2, 0.2)
    tau_ref_rate_s: float = 0.02  # dirty-derivative time constant of phi_des, theta_des
    max_tilt_deg: float = 35.0
    # Limits (only with saturating motors, i.e. thrust_max_N given):
    thrust_reserve_fraction: float = 0.1
    yaw_margin_fraction: float = 0.2  # share of the motors' margin the yaw torque may use

    def __post_init__(self) -> None:
        check_gains(self, "SMC")
        if not 0 < self.max_tilt_deg < 90:
            raise ValueError(f"max_tilt_deg must be in (0, 90), got {self.max_tilt_deg}")
        if not self.tau_ref_rate_s > 0:
            raise ValueError(f"tau_ref_rate_s must be > 0, got {self.tau_ref_rate_s}")
        if not 0 <= self.thrust_reserve_fraction < 0.5:
            raise ValueError(f"thrust_reserve_fraction must be in [0, 0.5), got {self.thrust_reserve_fraction}")
        if not 0 <= self.yaw_margin_fraction <= 1:
            raise ValueError(f"yaw_margin_fraction must be in [0, 1], got {self.yaw_margin_fraction}")

    @property
    def uses_sign(self) -> bool:
        return any(e == 0.0 for e in triple(self.eta_pos) + triple(self.eta_att))


def torque_bounds(params: QuadrotorParams, T, tau_psi, yaw_margin_fraction: float, xp) -> tuple:
    """Largest ``|tau|`` per axis (roll, pitch, yaw) [N m] keeping every motor force (M3) in
    ``[0, F_max]`` at collective thrust ``T`` with the yaw torque ``tau_psi`` (clipped first,
    to ``yaw_margin_fraction`` of the margin) [ADD]."""
    return motor_torque_limits(params.motor_force_max_N, params.arm_length_m, params.yaw_moment_ratio_m, T, tau_psi,
                               yaw_margin_fraction)


@jitable
def motor_torque_limits(f_max, l, c, T, tau_psi, yaw_margin_fraction) -> tuple:
    """:func:`torque_bounds` on plain numbers: ``f_max`` [N] per motor, arm ``l`` [m], yaw
    moment ratio ``c`` [m]."""
    xp = backend(tau_psi)
    a = 0.25 * T
    margin = xp.maximum(xp.minimum(a, f_max - a), 0.0)
    psi_max = 4.0 * c * yaw_margin_fraction * margin
    y = xp.clip(tau_psi, -psi_max, psi_max) / (4.0 * c)
    phi_max = 2.0 * l * xp.maximum(xp.minimum(a + y, f_max - a - y), 0.0)  # motors 2, 4
    theta_max = 2.0 * l * xp.maximum(xp.minimum(a - y, f_max - a + y), 0.0)  # motors 1, 3
    return phi_max, theta_max, psi_max


_MIN_VERTICAL_FRACTION = 0.05  # as the PID: az + g floored at 5% of g (rotors only push up)
_MIN_TILT_COS = 0.2


# -- the laws, on plain numbers (floats, or (N,) arrays): the one source of the SMC ---------
@jitable
def smc_position(k, state: State, ref: Reference):
    """(C1)–(C3), (C7), (C8), (C10): ``(thrust, phi_d, theta_d, psi_d, (S_x, S_y, S_z))``.

    ``k``: (lambda1..3, k1..3, eta1..3, m, g, tilt limit [rad], thrust limit flag (1.0 / 0.0),
    thrust limit [N], thrust reserve fraction).
    """
    l1, l2, l3, k1, k2, k3, n1, n2, n3, m, g, tilt, has_tmax, tmax, reserve = k
    x, y, z = state.position_m
    xp = backend(x)
    vx, vy, vz = state.velocity_m_s
    rx, ry, rz = ref.position_m
    rvx, rvy, rvz = ref.velocity_m_s
    rax, ray, raz = ref.acceleration_m_s2
    # (C7): errors, reference minus actual.
    e1, e2 = rx - x, rvx - vx
    e3, e4 = ry - y, rvy - vy
    e5, e6 = rz - z, rvz - vz
    # (C8): S = -(e_even + lambda e_odd), the "actual minus reference" orientation.
    s_x = -(e2 + l1 * e1)
    s_y = -(e4 + l2 * e3)
    s_z = -(e6 + l3 * e5)
    ux = -k1 * switch(s_x, n1, xp) + rax + l1 * e2  # (C1)
    uy = -k2 * switch(s_y, n2, xp) + ray + l2 * e4  # (C2)
    az = -k3 * switch(s_z, n3, xp) + raz + l3 * e6  # bracket of (C3), minus g
    gz = xp.maximum(az + g, _MIN_VERTICAL_FRACTION * g)
    # (C10): exact inversion of (M1) for the desired attitude, heading psi_des.
    psi_d = ref.yaw_rad
    cpsi, spsi = xp.cos(psi_d), xp.sin(psi_d)
    t_norm = xp.sqrt(ux * ux + uy * uy + gz * gz)
    phi_d = xp.asin(xp.clip((ux * spsi - uy * cpsi) / t_norm, -1.0, 1.0))
    theta_d = xp.atan2(ux * cpsi + uy * spsi, gz)
    phi_d = xp.clip(phi_d, -tilt, tilt)
    theta_d = xp.clip(theta_d, -tilt, tilt)
    # (C3): u = m / (cos(theta) cos(phi)) (-k3 sign(S_z) + zddot_r + g + lambda3 e6), with the
    # measured angles; the cosine is floored so a large tilt cannot ask for unbounded thrust.
    phi, theta, _ = state.euler_rad
    thrust = m * gz / xp.maximum(xp.cos(phi) * xp.cos(theta), _MIN_TILT_COS)
    if has_tmax > 0.0:
        thrust = xp.clip(thrust, reserve * tmax, (1.0 - reserve) * tmax)
    return thrust, phi_d, theta_d, psi_d, (s_x, s_y, s_z)


@jitable
def smc_attitude(k, phi_f, theta_f, ready, dt, state: State, phi_r, theta_r, psi_r, thrust, integrate):
    """(C4)–(C6), (C9) and the dirty derivative of the desired angles:
    ``(u_phi, u_theta, u_psi, (phi_f, theta_f), (phidot_r, thetadot_r), (S_phi, S_theta, S_psi))``.

    ``k``: (lambda6, 5, 4, k6, 5, 4, eta6, 5, 4, tau_f [s], Ixx, Iyy, Izz, thrust limit flag,
    yaw margin fraction, F_max, arm, yaw moment ratio); ``phi_f, theta_f``: the filter states,
    started at the desired angles when ``ready`` is 0; ``dt``: time since the last call.
    """
    l6, l5, l4, k6, k5, k4, n6, n5, n4, tau_f, ixx, iyy, izz, has_tmax, yaw_margin, f_max, arm, cyaw = k
    phi, theta, psi = state.euler_rad
    p, q, r = state.body_rates_rad_s
    xp = backend(phi)
    # Desired-angle rates: first-order dirty derivative (time constant tau_ref_rate_s),
    # discretised exactly; started at the first desired angle (no spike at t = 0).
    if not ready > 0.0:
        phi_f, theta_f = phi_r + 0.0 * phi_r, theta_r + 0.0 * theta_r
    phidot_r = (phi_r - phi_f) / tau_f
    thetadot_r = (theta_r - theta_f) / tau_f
    # The filter's state equation d(phi_f)/dt = (phi_r - phi_f) / tau_f is the rate itself.
    if integrate and dt > 0.0:
        # Sampled: the filter discretised exactly for a desired angle held over dt.
        a = 1.0 - math.exp(-dt / tau_f)
        phi_f = phi_f + a * (phi_r - phi_f)
        theta_f = theta_f + a * (theta_r - theta_f)
    phidot, thetadot, psidot = euler_rates_from_body_rates(phi, theta, p, q, r)  # (6)
    # (C7): e7..e12 (psidot_r = 0, desired angular accelerations 0).
    e7, e8 = xp.wrap_pi(psi_r - psi), -psidot
    e9, e10 = theta_r - theta, thetadot_r - thetadot
    e11, e12 = phi_r - phi, phidot_r - phidot
    s_psi = -(e8 + l4 * e7)  # (C8)
    s_theta = -(e10 + l5 * e9)
    s_phi = -(e12 + l6 * e11)
    tau_psi = -k4 * switch(s_psi, n4, xp) + l4 * e8  # (C4)
    tau_theta = -k5 * switch(s_theta, n5, xp) + l5 * e10  # (C5) [CORR C-5: k5]
    tau_phi = -k6 * switch(s_phi, n6, xp) + l6 * e12  # (C6) [CORR C-5: k6]
    u_phi = ixx * tau_phi - (iyy - izz) * q * r  # (C9)
    u_theta = iyy * tau_theta - (izz - ixx) * r * p
    u_psi = izz * tau_psi - (ixx - iyy) * p * q
    if has_tmax > 0.0:  # [ADD] what the motors can give at this thrust
        bf, bt, bp = motor_torque_limits(f_max, arm, cyaw, thrust, u_psi, yaw_margin)
        u_psi = xp.clip(u_psi, -bp, bp)
        u_phi = xp.clip(u_phi, -bf, bf)
        u_theta = xp.clip(u_theta, -bt, bt)
    return u_phi, u_theta, u_psi, (phi_f, theta_f), (phidot_r, thetadot_r), (s_phi, s_theta, s_psi)


@jitable
def smc_update(k, mem, t, state: State, ref: Reference):
    """Direct mode, one sampled call: ``(thrust, u_phi, u_theta, u_psi, mem, info)``.

    ``k`` = (position, attitude constants) of :func:`smc_position`, :func:`smc_attitude`;
    ``mem`` = (phi_f, theta_f, filter ready 1.0 / 0.0, t_prev_att); ``info``: the surfaces
    (S_x, S_y, S_z, S_phi, S_theta, S_psi) and (phi_des, theta_des, phidot_des, thetadot_des).
    """
    kpos, katt = k
    phi_f, theta_f, ready, t_prev = mem
    thrust, phi_d, theta_d, psi_d, spos = smc_position(kpos, state, ref)
    u_phi, u_theta, u_psi, filt, rates, satt = smc_attitude(katt, phi_f, theta_f, ready, t - t_prev, state,
                                                            phi_d, theta_d, psi_d, thrust, True)
    info = (spos[0], spos[1], spos[2], satt[0], satt[1], satt[2], phi_d, theta_d, rates[0], rates[1])
    return thrust, u_phi, u_theta, u_psi, (filt[0], filt[1], 1.0, t), info


@jitable
def smc_continuous(k, mem, t, state: State, ref: Reference):
    """Continuous time, one evaluation (studies/continuous.py: at every RK4 stage):
    ``(thrust, u_phi, u_theta, u_psi, mem, info, dx)``, the laws at the filter states
    ``mem[0:2]`` without advancing them (the first call starts them at the desired angles),
    and ``dx`` = d/dt of the filter states, the desired-angle rates. ``k``, ``mem``, ``info``:
    as :func:`smc_update`'s."""
    kpos, katt = k
    phi_f, theta_f, ready, t_prev = mem
    thrust, phi_d, theta_d, psi_d, spos = smc_position(kpos, state, ref)
    u_phi, u_theta, u_psi, filt, rates, satt = smc_attitude(katt, phi_f, theta_f, ready, t - t_prev, state,
                                                            phi_d, theta_d, psi_d, thrust, False)
    info = (spos[0], spos[1], spos[2], satt[0], satt[1], satt[2], phi_d, theta_d, rates[0], rates[1])
    return thrust, u_phi, u_theta, u_psi, (filt[0], filt[1], 1.0, t), info, rates


class SMCController:
    """Classical SMC (spec §3.1): ``update`` returns a Wrench; the two parts are separable.

    ``thrust_max_N``: the collective-thrust limit the controller respects (``None`` for the
    thesis's ideal actuators).
    """

    name = "smc"
    interfaces = ("direct", "attitude", "rates")
    telemetry_needs = ("position", "velocity", "attitude", "body_rates")
    #: The law of one sampled call (what the compiled kernels run).
    law = staticmethod(smc_update)
    #: The law of one continuous-time evaluation (``evaluate``; the compiled continuous loop).
    continuous_law = staticmethod(smc_continuous)

    def __init__(self, params: QuadrotorParams, gains: SMCGains = SMCGains(),
                 thrust_max_N: Optional[float] = None) -> None:
        self.params = params
        self.gains = gains
        self.thrust_max_N = thrust_max_N
        self._lam_pos, self._k_pos, self._eta_pos = (triple(v) for v in (gains.lambda_pos, gains.k_pos, gains.eta_pos))
        self._lam_att, self._k_att, self._eta_att = (triple(v) for v in (gains.lambda_att, gains.k_att, gains.eta_att))
        self._tilt_max = math.radians(gains.max_tilt_deg)
        has_tmax = 0.0 if thrust_max_N is None else 1.0
        tmax = 0.0 if thrust_max_N is None else float(thrust_max_N)
        self._kpos = self._lam_pos + self._k_pos + self._eta_pos + (
            float(params.mass_kg), float(params.g_m_s2), self._tilt_max, has_tmax, tmax,
            float(gains.thrust_reserve_fraction))
        self._katt = self._lam_att + self._k_att + self._eta_att + (
            float(gains.tau_ref_rate_s), float(params.Ixx_kg_m2), float(params.Iyy_kg_m2), float(params.Izz_kg_m2),
            has_tmax, float(gains.yaw_margin_fraction), float(params.motor_force_max_N), float(params.arm_length_m),
            float(params.yaw_moment_ratio_m))
        self.reset(None, 0.0)

    def reset(self, state: Optional[State], t: float) -> None:
        zero = 0.0 * state.position_m[0] if state is not None else 0.0
        self._phi_f = self._theta_f = zero  # dirty-derivative filter states [rad]
        self._filter_ready = False
        self._t_prev_att = t
        self._s = dict.fromkeys(("S_x", "S_y", "S_z", "S_phi", "S_theta", "S_psi", "phi_des", "theta_des",
                                 "phidot_des", "thetadot_d"), zero)

    def internals(self) -> dict:
        """Sliding surfaces (C8) and desired angles of the last update (names <= 10 chars)."""
        return dict(self._s)

    # -- the compiled kernels' view (studies/compiled.py) -----------------------------------
    def kernel_constants(self) -> tuple:
        """``k`` of :func:`smc_update`: the gains and vehicle constants, plain floats."""
        return (tuple(float(v) for v in self._kpos), tuple(float(v) for v in self._katt))

    def kernel_memory(self) -> tuple:
        """``mem`` of :func:`smc_update`: the filter states, whether started, the last call's time."""
        return (self._phi_f, self._theta_f, 1.0 if self._filter_ready else 0.0, self._t_prev_att)

    def set_kernel_memory(self, mem) -> None:
        self._phi_f, self._theta_f, ready, self._t_prev_att = mem
        self._filter_ready = bool(np.all(np.asarray(ready) > 0.0))

    # -- position part: (C1)-(C3), (C10) -------------------------------------------------
    def _position(self, state: State, ref: Reference):
        thrust, phi_d, theta_d, psi_d, (s_x, s_y, s_z) = smc_position(self._kpos, state, ref)
        self._s.update(S_x=s_x, S_y=s_y, S_z=s_z, phi_des=phi_d, theta_des=theta_d)
        return thrust, phi_d, theta_d, psi_d

    # -- attitude part: (C4)-(C6), (C9) --------------------------------------------------
    def _attitude(self, t: float, state: State, phi_r, theta_r, psi_r, thrust, integrate: bool = True):
        u_phi, u_theta, u_psi, (self._phi_f, self._theta_f), self._dfilter, (s_phi, s_theta, s_psi) = smc_attitude(
            self._katt, self._phi_f, self._theta_f, 1.0 if self._filter_ready else 0.0, t - self._t_prev_att,
            state, phi_r, theta_r, psi_r, thrust, integrate)
        self._t_prev_att = t
        self._filter_ready = True
        phidot_r, thetadot_r = self._dfilter
        self._s.update(S_phi=s_phi, S_theta=s_theta, S_psi=s_psi, phidot_des=phidot_r, thetadot_d=thetadot_r)
        return u_phi, u_theta, u_psi

    # -- the contract -------------------------------------------------------------------
    def update(self, t: float, state: State, reference: Reference) -> Wrench:
        """Direct mode: thrust [N] (C3) and body torques [N m] (C9) for the physics."""
        thrust, u_phi, u_theta, u_psi, mem, info = smc_update((self._kpos, self._katt), self.kernel_memory(), t,
                                                              state, reference)
        self.set_kernel_memory(mem)
        self.set_kernel_info(t, info)
        return Wrench(thrust, (u_phi, u_theta, u_psi))

    def set_kernel_info(self, t: float, info) -> None:
        """What a law call reports besides its memory: the surfaces, desired angles and rates."""
        self._s.update(zip(("S_x", "S_y", "S_z", "S_phi", "S_theta", "S_psi", "phi_des", "theta_des", "phidot_des",
                            "thetadot_d"), info))
        self._dfilter = info[8:10]

    # -- continuous time (studies.continuous): the same laws, the filter integrated outside -----
    def internal_state(self) -> tuple:
        """The dirty-derivative filter states (phi_f, theta_f) [rad]."""
        return (self._phi_f, self._theta_f)

    def set_internal_state(self, x) -> None:
        self._phi_f, self._theta_f = x

    def evaluate(self, t: float, state: State, reference: Reference) -> Wrench:
        """The law at the current filter states, without advancing them (``update`` minus its
        exact filter step, :func:`smc_continuous`); the first call starts the filter at the
        desired angles."""
        thrust, u_phi, u_theta, u_psi, mem, info, _ = smc_continuous((self._kpos, self._katt), self.kernel_memory(),
                                                                     t, state, reference)
        self.set_kernel_memory(mem)
        self.set_kernel_info(t, info)
        return Wrench(thrust, (u_phi, u_theta, u_psi))

    def internal_derivative(self) -> tuple:
        """d/dt of ``internal_state()`` at the last ``evaluate``: the desired-angle rates."""
        return self._dfilter

    def position_loop(self, t: float, state: State, reference: Reference) -> AttitudeTarget:
        """Offboard ``attitude`` interface: the position part alone, (C1)–(C3) and (C10)."""
        thrust, phi_d, theta_d, psi_d = self._position(state, reference)
        return AttitudeTarget(thrust, quaternion_from_euler(phi_d, theta_d, psi_d))

    def attitude_loop(self, t: float, state: State, target: AttitudeTarget) -> Wrench:
        """The attitude part alone, (C4)–(C6) and (C9): torques that track ``target``."""
        phi_d, theta_d, psi_d = euler_from_quaternion(*target.attitude_q)
        torque = self._attitude(t, state, phi_d, theta_d, psi_d, target.thrust_N)
        return Wrench(target.thrust_N, torque)
