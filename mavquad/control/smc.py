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
    f_max, l, c = params.motor_force_max_N, params.arm_length_m, params.yaw_moment_ratio_m
    a = 0.25 * T
    margin = xp.maximum(xp.minimum(a, f_max - a), 0.0)
    psi_max = 4.0 * c * yaw_margin_fraction * margin
    y = xp.clip(tau_psi, -psi_max, psi_max) / (4.0 * c)
    phi_max = 2.0 * l * xp.maximum(xp.minimum(a + y, f_max - a - y), 0.0)  # motors 2, 4
    theta_max = 2.0 * l * xp.maximum(xp.minimum(a - y, f_max - a + y), 0.0)  # motors 1, 3
    return phi_max, theta_max, psi_max


_MIN_VERTICAL_FRACTION = 0.05  # as the PID: az + g floored at 5% of g (rotors only push up)
_MIN_TILT_COS = 0.2


class SMCController:
    """Classical SMC (spec §3.1): ``update`` returns a Wrench; the two parts are separable.

    ``thrust_max_N``: the collective-thrust limit the controller respects (``None`` for the
    thesis's ideal actuators).
    """

    name = "smc"
    interfaces = ("direct", "attitude", "rates")
    telemetry_needs = ("position", "velocity", "attitude", "body_rates")

    def __init__(self, params: QuadrotorParams, gains: SMCGains = SMCGains(),
                 thrust_max_N: Optional[float] = None) -> None:
        self.params = params
        self.gains = gains
        self.thrust_max_N = thrust_max_N
        self._lam_pos, self._k_pos, self._eta_pos = (triple(v) for v in (gains.lambda_pos, gains.k_pos, gains.eta_pos))
        self._lam_att, self._k_att, self._eta_att = (triple(v) for v in (gains.lambda_att, gains.k_att, gains.eta_att))
        self._tilt_max = math.radians(gains.max_tilt_deg)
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

    # -- position part: (C1)-(C3), (C10) -------------------------------------------------
    def _position(self, state: State, ref: Reference, xp):
        (l1, l2, l3), (k1, k2, k3), (n1, n2, n3) = self._lam_pos, self._k_pos, self._eta_pos
        m, g = self.params.mass_kg, self.params.g_m_s2
        x, y, z = state.position_m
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
        tilt = self._tilt_max
        phi_d = xp.clip(phi_d, -tilt, tilt)
        theta_d = xp.clip(theta_d, -tilt, tilt)
        # (C3): u = m / (cos(theta) cos(phi)) (-k3 sign(S_z) + zddot_r + g + lambda3 e6), with the
        # measured angles; the cosine is floored so a large tilt cannot ask for unbounded thrust.
        phi, theta, _ = state.euler_rad
        thrust = m * gz / xp.maximum(xp.cos(phi) * xp.cos(theta), _MIN_TILT_COS)
        if self.thrust_max_N is not None:
            r = self.gains.thrust_reserve_fraction
            thrust = xp.clip(thrust, r * self.thrust_max_N, (1.0 - r) * self.thrust_max_N)
        self._s.update(S_x=s_x, S_y=s_y, S_z=s_z, phi_des=phi_d, theta_des=theta_d)
        return thrust, phi_d, theta_d, psi_d

    # -- attitude part: (C4)-(C6), (C9) --------------------------------------------------
    def _attitude(self, t: float, state: State, phi_r, theta_r, psi_r, thrust, xp, integrate: bool = True):
        (l6, l5, l4), (k6, k5, k4), (n6, n5, n4) = self._lam_att, self._k_att, self._eta_att
        p_ = self.params
        # Desired-angle rates: first-order dirty derivative (time constant tau_ref_rate_s),
        # discretised exactly; started at the first desired angle (no spike at t = 0).
        dt = t - self._t_prev_att
        self._t_prev_att = t
        if not self._filter_ready:
            self._phi_f, self._theta_f = phi_r + 0.0 * phi_r, theta_r + 0.0 * theta_r
            self._filter_ready = True
        tau_f = self.gains.tau_ref_rate_s
        phidot_r = (phi_r - self._phi_f) / tau_f
        thetadot_r = (theta_r - self._theta_f) / tau_f
        # The filter's state equation d(phi_f)/dt = (phi_r - phi_f) / tau_f is the rate itself.
        self._dfilter = (phidot_r, thetadot_r)
        if integrate and dt > 0.0:
            # Sampled: the filter discretised exactly for a desired angle held over dt.
            a = 1.0 - math.exp(-dt / tau_f)
            self._phi_f = self._phi_f + a * (phi_r - self._phi_f)
            self._theta_f = self._theta_f + a * (theta_r - self._theta_f)
        phi, theta, psi = state.euler_rad
        p, q, r = state.body_rates_rad_s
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
        ixx, iyy, izz = p_.Ixx_kg_m2, p_.Iyy_kg_m2, p_.Izz_kg_m2
        u_phi = ixx * tau_phi - (iyy - izz) * q * r  # (C9)
        u_theta = iyy * tau_theta - (izz - ixx) * r * p
        u_psi = izz * tau_psi - (ixx - iyy) * p * q
        if self.thrust_max_N is not None:  # [ADD] what the motors can give at this thrust
            bf, bt, bp = torque_bounds(p_, thrust, u_psi, self.gains.yaw_margin_fraction, xp)
            u_psi = xp.clip(u_psi, -bp, bp)
            u_phi = xp.clip(u_phi, -bf, bf)
            u_theta = xp.clip(u_theta, -bt, bt)
        self._s.update(S_phi=s_phi, S_theta=s_theta, S_psi=s_psi, phidot_des=phidot_r, thetadot_d=thetadot_r)
        return u_phi, u_theta, u_psi

    # -- the contract -------------------------------------------------------------------
    def update(self, t: float, state: State, reference: Reference) -> Wrench:
        """Direct mode: thrust [N] (C3) and body torques [N m] (C9) for the physics."""
        xp = backend(state.position_m[0])
        thrust, phi_d, theta_d, psi_d = self._position(state, reference, xp)
        return Wrench(thrust, self._attitude(t, state, phi_d, theta_d, psi_d, thrust, xp))

    # -- continuous time (sitl.continuous): the same laws, the filter integrated outside -----
    def internal_state(self) -> tuple:
        """The dirty-derivative filter states (phi_f, theta_f) [rad]."""
        return (self._phi_f, self._theta_f)

    def set_internal_state(self, x) -> None:
        self._phi_f, self._theta_f = x

    def evaluate(self, t: float, state: State, reference: Reference) -> Wrench:
        """The law at the current filter states, without advancing them (``update`` minus its
        exact filter step); the first call starts the filter at the desired angles."""
        xp = backend(state.position_m[0])
        thrust, phi_d, theta_d, psi_d = self._position(state, reference, xp)
        return Wrench(thrust, self._attitude(t, state, phi_d, theta_d, psi_d, thrust, xp, integrate=False))

    def internal_derivative(self) -> tuple:
        """d/dt of ``internal_state()`` at the last ``evaluate``: the desired-angle rates."""
        return self._dfilter

    def position_loop(self, t: float, state: State, reference: Reference) -> AttitudeTarget:
        """Offboard ``attitude`` interface: the position part alone, (C1)–(C3) and (C10)."""
        thrust, phi_d, theta_d, psi_d = self._position(state, reference, backend(state.position_m[0]))
        return AttitudeTarget(thrust, quaternion_from_euler(phi_d, theta_d, psi_d))

    def attitude_loop(self, t: float, state: State, target: AttitudeTarget) -> Wrench:
        """The attitude part alone, (C4)–(C6) and (C9): torques that track ``target``."""
        phi_d, theta_d, psi_d = euler_from_quaternion(*target.attitude_q)
        torque = self._attitude(t, state, phi_d, theta_d, psi_d, target.thrust_N, backend(state.position_m[0]))
        return Wrench(target.thrust_N, torque)
