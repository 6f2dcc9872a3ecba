"""Cascaded PID baseline of the thesis's Chapter 4 comparison (spec §3.2, [RECON]).

Position part, eqs (P1)–(P4): a PID on the world position error gives a desired
acceleration, mapped by the exact inversion (C10) to thrust and desired roll/pitch.
Attitude part, eq (P5): a PID on the Euler-angle error gives body torques. Gains default
to spec §10.3. Works on one vehicle (floats) or a batch (numpy arrays of shape (N,)).

The laws are the module functions :func:`pid_position`, :func:`pid_attitude` and
:func:`pid_update` on plain numbers; :class:`PIDController` keeps their memory and is the
readable interface, and the compiled kernels (mavquad._jit, studies/compiled.py) run the same
functions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Optional

from mavquad._jit import jitable
from mavquad._xp import backend
from mavquad.control.types import AttitudeTarget, Reference, State, Wrench
from mavquad.frames import euler_from_quaternion, euler_rates_from_body_rates, quaternion_from_euler
from mavquad.vehicle import QuadrotorParams


@dataclass(frozen=True)
class PIDGains:
    """Spec §10.3. Position gains per axis (x, y, z); attitude gains in 1/s² and 1/s."""

    kp_pos: tuple = (4.0, 4.0, 4.0)  # 1/s^2
    ki_pos: tuple = (1.0, 1.0, 1.0)  # 1/s^3
    kd_pos: tuple = (3.5, 3.5, 3.5)  # 1/s
    kp_att: float = 400.0  # roll, pitch
    ki_att: float = 0.0
    kd_att: float = 40.0
    kp_yaw: float = 100.0
    kd_yaw: float = 20.0
    max_tilt_deg: float = 35.0
    # Anti-windup: each position integrator is clamped so that its contribution stays
    # within this acceleration, and it stops integrating while a limit is active.
    integral_limit_m_s2: float = 2.0
    attitude_integral_limit_rad_s2: float = 20.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            vals = v if isinstance(v, tuple) else (v,)
            if len(vals) not in (1, 3) or not all(isinstance(a, (int, float)) and math.isfinite(a) and a >= 0
                                                  for a in vals):
                raise ValueError(f"PID gain {f.name} must be non-negative finite number(s), got {v!r}")
        if not 0 < self.max_tilt_deg < 90:
            raise ValueError(f"max_tilt_deg must be in (0, 90), got {self.max_tilt_deg}")


_MIN_VERTICAL_FRACTION = 0.05


def _triple(v) -> tuple:
    """A per-axis gain (x, y, z) from one number, a 1-tuple or a 3-tuple."""
    if isinstance(v, tuple):
        return tuple(float(a) for a in v) if len(v) == 3 else (float(v[0]),) * 3
    return (float(v),) * 3



# -- the laws, on plain numbers (floats, or (N,) arrays): the one source of the PID ---------
@jitable
def pid_position(k, ix, iy, iz, dt, state: State, ref: Reference, integrate):
    """(P1)–(P4): ``(thrust, phi_c, theta_c, psi_d, (ix, iy, iz), dI, limited)``.

    ``k``: (kp x y z, ki x y z, kd x y z, integrator clamps x y z, tilt limit [rad], g, m,
    thrust limit flag (1.0 / 0.0), thrust limit [N]); ``ix, iy, iz``: the integrators [m s];
    ``dt``: time since the last call [s] (explicit Euler with this call's error when
    ``integrate``); ``dI``: d/dt of the integrators (conditional integration).
    """
    kpx, kpy, kpz, kix, kiy, kiz, kdx, kdy, kdz, imx, imy, imz, tilt_max, g, mass, has_tmax, tmax = k
    x, y, z = state.position_m
    xp = backend(x)
    vx, vy, vz = state.velocity_m_s
    rx, ry, rz = ref.position_m
    rvx, rvy, rvz = ref.velocity_m_s
    rax, ray, raz = ref.acceleration_m_s2
    ex, ey, ez = rx - x, ry - y, rz - z  # (P1)
    # (P2), derivative on the velocity error (zero reference velocity for a step).
    ux = kpx * ex + kix * ix + kdx * (rvx - vx) + rax
    uy = kpy * ey + kiy * iy + kdy * (rvy - vy) + ray
    gz_cmd = kpz * ez + kiz * iz + kdz * (rvz - vz) + raz + g
    # Rotors only push up: a descent asking for more than free fall (az + g < 0) would
    # flip atan2 to a 180° pitch. Floor the vertical specific force at 5% of g instead.
    gz = xp.maximum(gz_cmd, _MIN_VERTICAL_FRACTION * g)
    # (C10) with heading psi_des: exact inversion of (M1) for the desired attitude (P3).
    psi_d = ref.yaw_rad
    cpsi, spsi = xp.cos(psi_d), xp.sin(psi_d)
    t_norm = xp.sqrt(ux * ux + uy * uy + gz * gz)
    phi_d = xp.asin(xp.clip((ux * spsi - uy * cpsi) / xp.maximum(t_norm, 1e-9), -1.0, 1.0))
    theta_d = xp.atan2(ux * cpsi + uy * spsi, gz)
    phi_c = xp.clip(phi_d, -tilt_max, tilt_max)
    theta_c = xp.clip(theta_d, -tilt_max, tilt_max)
    # (P4) thrust with the measured attitude; the cosine is floored so that a large
    # tilt cannot ask for unbounded thrust.
    phi, theta, _ = state.euler_rad
    tilt_cos = xp.maximum(xp.cos(phi) * xp.cos(theta), 0.2)
    thrust = xp.maximum(mass * gz / tilt_cos, 0.0)
    limited = (phi_c != phi_d) | (theta_c != theta_d) | (gz != gz_cmd)
    if has_tmax > 0.0:
        capped = xp.minimum(thrust, tmax)
        limited = limited | (capped != thrust)
        thrust = capped
    # Conditional integration (anti-windup): integrate only while no limit is active.
    # d/dt of the integrators: the error, 0 while a limit is active, 0 at a clamp it
    # pushes past (the one law both integration modes use).
    zero = 0.0 * ex
    rx_, ry_, rz_ = xp.where(limited, zero, ex), xp.where(limited, zero, ey), xp.where(limited, zero, ez)
    dI = (xp.where(((ix >= imx) & (rx_ > 0.0)) | ((ix <= -imx) & (rx_ < 0.0)), zero, rx_),
          xp.where(((iy >= imy) & (ry_ > 0.0)) | ((iy <= -imy) & (ry_ < 0.0)), zero, ry_),
          xp.where(((iz >= imz) & (rz_ > 0.0)) | ((iz <= -imz) & (rz_ < 0.0)), zero, rz_))
    if integrate and dt > 0.0:
        # Sampled: explicit Euler over the time since the last call, with this call's error.
        ix = xp.clip(ix + dt * rx_, -imx, imx)
        iy = xp.clip(iy + dt * ry_, -imy, imy)
        iz = xp.clip(iz + dt * rz_, -imz, imz)
    return thrust, phi_c, theta_c, psi_d, (ix, iy, iz), dI, limited


@jitable
def pid_attitude(k, iphi, itheta, dt, state: State, phi_d, theta_d, psi_d, integrate):
    """(P5): ``(u_phi, u_theta, u_psi, (iphi, itheta), dI_att)``.

    ``k``: the attitude gains pre-multiplied by the inertia (kp, ki, kd roll; kp, ki, kd
    pitch; kp, kd yaw) and the integrator clamp [rad s] (0: no attitude integrator).
    """
    kp_r, ki_r, kd_r, kp_p, ki_p, kd_p, kp_y, kd_y, ilim = k
    phi, theta, psi = state.euler_rad
    p, q, r = state.body_rates_rad_s
    xp = backend(phi)
    # Euler rates from body rates, eq (6), for the derivative terms.
    phidot, thetadot, psidot = euler_rates_from_body_rates(phi, theta, p, q, r)
    e_phi = phi_d - phi
    e_theta = theta_d - theta
    e_psi = xp.wrap_pi(psi_d - psi)
    zero = 0.0 * e_phi
    if ilim > 0.0:
        dI = (xp.where(((iphi >= ilim) & (e_phi > 0.0)) | ((iphi <= -ilim) & (e_phi < 0.0)), zero, e_phi),
              xp.where(((itheta >= ilim) & (e_theta > 0.0)) | ((itheta <= -ilim) & (e_theta < 0.0)), zero, e_theta))
    else:
        dI = (zero, zero)
    if integrate and dt > 0.0 and ilim > 0.0:
        iphi = xp.clip(iphi + dt * e_phi, -ilim, ilim)
        itheta = xp.clip(itheta + dt * e_theta, -ilim, ilim)
    # Gains are pre-multiplied by the inertia: U = I (Kp e + Ki integral - Kd rate).
    u_phi = kp_r * e_phi + ki_r * iphi - kd_r * phidot
    u_theta = kp_p * e_theta + ki_p * itheta - kd_p * thetadot
    u_psi = kp_y * e_psi - kd_y * psidot
    return u_phi, u_theta, u_psi, (iphi, itheta), dI


@jitable
def pid_update(k, mem, t, state: State, ref: Reference):
    """Direct mode, one sampled call: ``(thrust, u_phi, u_theta, u_psi, mem, limited)``.

    ``k`` = (position gains, attitude gains) of :func:`pid_position`, :func:`pid_attitude`;
    ``mem`` = (ix, iy, iz, iphi, itheta, t_prev, t_prev_att), the controller's memory.
    """
    kpos, katt = k
    ix, iy, iz, iphi, itheta, t_prev, t_prev_att = mem
    thrust, phi_d, theta_d, psi_d, ipos, _, limited = pid_position(kpos, ix, iy, iz, t - t_prev, state, ref, True)
    u_phi, u_theta, u_psi, iatt, _ = pid_attitude(katt, iphi, itheta, t - t_prev_att, state, phi_d, theta_d,
                                                  psi_d, True)
    return thrust, u_phi, u_theta, u_psi, (ipos[0], ipos[1], ipos[2], iatt[0], iatt[1], t, t), limited


@jitable
def pid_continuous(k, mem, t, state: State, ref: Reference):
    """Continuous time, one evaluation (studies/continuous.py: at every RK4 stage):
    ``(thrust, u_phi, u_theta, u_psi, mem, limited, dx)``, the laws (P1)–(P5) at the
    integrators ``mem[0:5]`` without integrating them, and ``dx`` their rates (the
    conditional integration of :func:`pid_position`, :func:`pid_attitude`). ``k``, ``mem``:
    as :func:`pid_update`'s."""
    kpos, katt = k
    ix, iy, iz, iphi, itheta, t_prev, t_prev_att = mem
    thrust, phi_d, theta_d, psi_d, ipos, dI, limited = pid_position(kpos, ix, iy, iz, t - t_prev, state, ref, False)
    u_phi, u_theta, u_psi, iatt, dIa = pid_attitude(katt, iphi, itheta, t - t_prev_att, state, phi_d, theta_d,
                                                    psi_d, False)
    return (thrust, u_phi, u_theta, u_psi, (ipos[0], ipos[1], ipos[2], iatt[0], iatt[1], t, t), limited,
            (dI[0], dI[1], dI[2], dIa[0], dIa[1]))


class PIDController:
    """Cascaded PID (spec §3.2): ``update`` returns a Wrench; the two parts are separable.

    ``thrust_max_N``: the collective-thrust limit the controller respects (``None`` for the
    thesis's ideal actuators); reaching it freezes the position integrators (anti-windup).
    """

    name = "pid"
    interfaces = ("direct", "attitude", "rates")
    telemetry_needs = ("position", "velocity", "attitude", "body_rates")
    #: The law of one sampled call (what the compiled kernels run).
    law = staticmethod(pid_update)
    #: The law of one continuous-time evaluation (``evaluate``; the compiled continuous loop).
    continuous_law = staticmethod(pid_continuous)

    def __init__(self, params: QuadrotorParams, gains: PIDGains = PIDGains(),
                 thrust_max_N: Optional[float] = None) -> None:
        self.params = params
        self.gains = gains
        self.thrust_max_N = thrust_max_N
        g = gains
        kp, ki, kd = (_triple(v) for v in (g.kp_pos, g.ki_pos, g.kd_pos))
        # Integrator clamps (anti-windup): |Ki * integral| <= integral_limit_m_s2.
        imax = tuple(g.integral_limit_m_s2 / k if k > 0 else 0.0 for k in ki)
        self._pos_gains = kp + ki + kd + imax + (
            math.radians(g.max_tilt_deg), float(params.g_m_s2), float(params.mass_kg),
            0.0 if thrust_max_N is None else 1.0, 0.0 if thrust_max_N is None else float(thrust_max_N))
        self._att_gains = (params.Ixx_kg_m2 * g.kp_att, params.Ixx_kg_m2 * g.ki_att, params.Ixx_kg_m2 * g.kd_att,
                           params.Iyy_kg_m2 * g.kp_att, params.Iyy_kg_m2 * g.ki_att, params.Iyy_kg_m2 * g.kd_att,
                           params.Izz_kg_m2 * g.kp_yaw, params.Izz_kg_m2 * g.kd_yaw,
                           g.attitude_integral_limit_rad_s2 / g.ki_att if g.ki_att > 0 else 0.0)
        self.reset(None, 0.0)

    def reset(self, state: Optional[State], t: float) -> None:
        zero = 0.0 * state.position_m[0] if state is not None else 0.0
        self._ix = self._iy = self._iz = zero  # ∫ e_pos dt per axis [m s]
        self._iphi = self._itheta = zero  # ∫ e_att dt [rad s]
        self._t_prev = self._t_prev_att = t
        self.limited = False  # a tilt or thrust limit was active at the last update

    def internals(self) -> dict:
        """The integrator states [m s, rad s] (names <= 10 chars, for NAMED_VALUE_FLOAT logging)."""
        return {"i_x": self._ix, "i_y": self._iy, "i_z": self._iz, "i_phi": self._iphi, "i_theta": self._itheta}

    # -- the compiled kernels' view (studies/compiled.py) -----------------------------------
    def kernel_constants(self) -> tuple:
        """``k`` of :func:`pid_update`: the gains, plain floats."""
        return (tuple(float(v) for v in self._pos_gains), tuple(float(v) for v in self._att_gains))

    def kernel_memory(self) -> tuple:
        """``mem`` of :func:`pid_update`: the integrators and the times of the last calls."""
        return (self._ix, self._iy, self._iz, self._iphi, self._itheta, self._t_prev, self._t_prev_att)

    def set_kernel_memory(self, mem) -> None:
        self._ix, self._iy, self._iz, self._iphi, self._itheta, self._t_prev, self._t_prev_att = mem

    # -- position part: (P1)-(P4) -------------------------------------------------------
    def _position(self, t: float, state: State, ref: Reference, integrate: bool = True):
        thrust, phi_c, theta_c, psi_d, ipos, _, self.limited = pid_position(
            self._pos_gains, self._ix, self._iy, self._iz, t - self._t_prev, state, ref, integrate)
        self._ix, self._iy, self._iz = ipos
        return thrust, phi_c, theta_c, psi_d

    # -- attitude part: (P5) ------------------------------------------------------------
    def _attitude(self, t: float, state: State, phi_d, theta_d, psi_d, integrate: bool = True):
        u_phi, u_theta, u_psi, iatt, _ = pid_attitude(
            self._att_gains, self._iphi, self._itheta, t - self._t_prev_att, state, phi_d, theta_d, psi_d, integrate)
        self._t_prev_att = t
        self._iphi, self._itheta = iatt
        return u_phi, u_theta, u_psi

    # -- the contract -------------------------------------------------------------------
    def update(self, t: float, state: State, reference: Reference) -> Wrench:
        """Direct mode: thrust [N] and body torques [N m] for the physics (:func:`pid_update`)."""
        thrust, u_phi, u_theta, u_psi, mem, info = pid_update(
            (self._pos_gains, self._att_gains), self.kernel_memory(), t, state, reference)
        self.set_kernel_memory(mem)
        self.set_kernel_info(t, info)
        return Wrench(thrust, (u_phi, u_theta, u_psi))

    # -- continuous time (studies.continuous): the same laws, the integrators integrated outside --
    def internal_state(self) -> tuple:
        """The integrators (x, y, z position; roll, pitch attitude) [m s, rad s]."""
        return (self._ix, self._iy, self._iz, self._iphi, self._itheta)

    def set_internal_state(self, x) -> None:
        self._ix, self._iy, self._iz, self._iphi, self._itheta = x

    def evaluate(self, t: float, state: State, reference: Reference) -> Wrench:
        """The law at the current integrator states, without integrating them: ``update``
        minus its explicit-Euler step (:func:`pid_continuous`); ``internal_derivative`` then
        gives their rates."""
        thrust, u_phi, u_theta, u_psi, mem, info, self._dx = pid_continuous(
            (self._pos_gains, self._att_gains), self.kernel_memory(), t, state, reference)
        self.set_kernel_memory(mem)
        self.set_kernel_info(t, info)
        return Wrench(thrust, (u_phi, u_theta, u_psi))

    def set_kernel_info(self, t: float, info) -> None:
        """What a law call reports besides its memory (``limited``), as ``update`` keeps it."""
        self.limited = info

    def internal_derivative(self) -> tuple:
        """d/dt of ``internal_state()`` at the last ``evaluate`` (conditional integration)."""
        return self._dx

    def position_loop(self, t: float, state: State, reference: Reference) -> AttitudeTarget:
        """Offboard ``attitude`` interface: the position part alone (P1)–(P4)."""
        thrust, phi_d, theta_d, psi_d = self._position(t, state, reference)
        self._t_prev = t
        return AttitudeTarget(thrust, quaternion_from_euler(phi_d, theta_d, psi_d))

    def attitude_loop(self, t: float, state: State, target: AttitudeTarget) -> Wrench:
        """The attitude part alone (P5): torques that track ``target``."""
        phi_d, theta_d, psi_d = euler_from_quaternion(*target.attitude_q)
        torque = self._attitude(t, state, phi_d, theta_d, psi_d)
        return Wrench(target.thrust_N, torque)
