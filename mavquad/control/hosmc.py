"""Control Design I: the higher-order (multiple-sliding-surface) SMC of the thesis (spec §4).

Every channel has a first-order surface ``S = (velocity error) + lambda (position error)``
and the law also uses ``dS/dt``, which holds the acceleration error: the control variable is
one derivative higher (jerk level). The position part, eqs (15), (18), (20), outputs
``Tdot``, ``thetadot_des``, ``phidot_des``; the attitude part, eqs (22), (24), (26), outputs
``taudot``. These are integrated into the controller's own states ``T, phi_des, theta_des,
tau_phi, tau_theta, tau_psi`` (Fig. 2, spec §4.6), which are the applied inputs; the
switching terms act before an integrator, so the applied inputs chatter much less. The
reference's derivatives enter as the laws write them: its velocity and acceleration in the
surfaces and the ``lambda (ddot_des - ddot)`` terms, its jerk (``Reference.jerk_m_s3``) as the
Vxddot_des, Vyddot_des, Vzddot_des of (18), (20), (15) (0 for the thesis's steps; a trajectory
supplies it, mavquad/control/trajectory.py).

Signal choices (spec §4.6, A-7 to A-10): ``dS/dt`` uses the measured acceleration (the
State's ``acceleration_m_s2``, world, and ``angular_acceleration_rad_s2``, body); the
``lambda (ddot_des - ddot)`` terms use the model acceleration without disturbance;
the linear acceleration in the position surfaces' ``dS/dt`` is ``accel_signal`` [ADD]:
"measured" (the thesis, the default: the State's acceleration as it comes), "lowpass"
(a first-order low-pass of it at ``accel_cutoff_hz``, ``y += (1 - exp(-2 pi fc dt)) (u - y)``
with the controller's own time step, as PX4 filters its IMU at IMU_ACCEL_CUTOFF = 30 Hz) or
"model" (the model's own acceleration from the controller's thrust state and the measured
attitude, ``a = R e3 T / m - g e3``: no IMU needed, and no disturbance seen through dS/dt;
an error in the thrust the vehicle really makes, e.g. its hover thrust, becomes a steady
position offset) or "complementary" (the model's acceleration plus the low-passed difference
measured - model at ``accel_cutoff_hz``: the model above the cut-off, the IMU below it, so
the IMU's noise is filtered while its mean corrects the model's thrust error and a slow
disturbance is still seen);
a real IMU's noise (PX4 SIH: sigma 0.4-1.1 m/s^2) fed straight into dS/dt makes the desired
attitude chatter (docs/real_vehicles.md);
trigonometric and rate terms use the measured angles and Euler rates (6) and the state T;
desired second and third derivatives of the attitude references are 0. The x/y laws are
derived for psi = 0 (spec A-11): x and y are taken in the frame of the measured heading,
where ``xddot = (T/m) c_phi s_theta`` and ``yddot = -(T/m) s_phi`` hold exactly.

Integration (explicit Euler at the controller's own rate): each call first advances the
states over the time since the previous call with the derivatives computed then, then
evaluates the laws at the new states (evaluation order of spec §4.6) and returns the states.

Switching function: ``sat(s) = s / (|s| + eta)`` with a separate eta per surface and for
S and dS/dt (spec §4.7, A-12); ``eta = 0`` selects ``sign(s)``.

Anti-windup [ADD, spec §2.7, A-3], active when the controller is given ``thrust_max_N``
(the motors saturate): T is clamped to ``[r, 1 - r] * thrust_max_N`` (``r`` =
``thrust_reserve_fraction``, leaving every motor a torque margin), ``phi_des`` and
``theta_des`` to the tilt limit, and each torque to what the motors can produce at the
current T and yaw torque (every allocated force (M3) within ``[0, F_max]``); while a state
sits on a bound its derivative is zeroed if it points outward (conditional integration),
and a clamped ``Tdot``, ``phidot_des``, ``thetadot_des`` is what the later laws see. With
ideal actuators (the thesis, the default) nothing is clamped.

Gains default to spec §10.1. Floats (one vehicle) or numpy arrays of shape (N,) (a batch).
Pure: no I/O, no clocks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Optional

import numpy as np

from mavquad._jit import jitable
from mavquad._xp import backend
from mavquad.control.smc import motor_torque_limits, switch, triple
from mavquad.control.types import AttitudeTarget, Reference, State, Wrench
from mavquad.frames import (body_rates_from_euler_rates, euler_from_quaternion, euler_rates_from_body_rates,
                            quaternion_from_euler)
from mavquad.vehicle import QuadrotorParams


@dataclass(frozen=True)
class HOSMCGains:
    """Spec §10.1, named by role (spec A-31); per axis (x, y, z) and per (phi, theta, psi).

    Thesis labels: position channels (15)–(20): ``k_S`` = K1 (on S) [1/s^2], ``k_sgnS`` =
    K2 (on sw(S)) [m/s^3], ``k_sgnSd`` = K3 (on sw(dS/dt)) [m/s^3], ``k_Sd`` = K4 (on
    dS/dt) [1/s]. Attitude channels (22)–(26) swap the indices: ``k_S`` = K1, ``k_sgnS``
    = K2 [rad/s^3], ``k_Sd`` = K3 (on dS/dt), ``k_sgnSd`` = K4 (on sw(dS/dt)).
    ``eta_*``: boundary layers of sat (units of the surface); 0 selects sign().
    """

    lambda_pos: tuple = (1.0, 1.0, 1.0)  # lambda_x, lambda_y, lambda_z [1/s]
    k_S_pos: tuple = (40.0, 40.0, 40.0)
    k_sgnS_pos: tuple = (1.0, 1.0, 1.0)
    k_sgnSd_pos: tuple = (0.5, 0.5, 0.5)
    k_Sd_pos: tuple = (6.0, 6.0, 6.0)
    eta_S_pos: tuple = (0.05, 0.05, 0.05)  # [m/s]
    eta_Sd_pos: tuple = (0.05, 0.05, 0.05)  # [m/s^2]
    lambda_att: tuple = (20.0, 20.0, 5.0)  # lambda_phi, lambda_theta, lambda_psi [1/s]
    k_S_att: tuple = (1600.0, 1600.0, 100.0)
    k_sgnS_att: tuple = (2.0, 2.0, 0.5)
    k_Sd_att: tuple = (80.0, 80.0, 20.0)
    k_sgnSd_att: tuple = (1.0, 1.0, 0.5)
    eta_S_att: tuple = (0.05, 0.05, 0.05)  # [rad/s]
    eta_Sd_att: tuple = (0.05, 0.05, 0.05)  # [rad/s^2]
    # Anti-windup (only with saturating motors, i.e. thrust_max_N given):
    max_tilt_deg: float = 35.0
    max_attitude_lead_deg: float = 10.0  # |phi_des - phi|, |theta_des - theta| bound
    max_attitude_rate_deg_s: float = 60.0  # |phidot_des|, |thetadot_des| bound
    thrust_reserve_fraction: float = 0.1
    yaw_margin_fraction: float = 0.2  # share of the motors' margin the yaw torque may use
    # The linear acceleration in dS/dt of the position surfaces (module docstring) [ADD]:
    accel_signal: str = "measured"  # "measured" (thesis) | "lowpass" | "model" | "complementary"
    # "lowpass", "complementary": first-order cut-off (30 Hz: PX4's IMU_ACCEL_CUTOFF default)
    accel_cutoff_hz: float = 30.0

    def __post_init__(self) -> None:
        if self.accel_signal not in ACCEL_SIGNALS:
            raise ValueError(f"accel_signal must be one of {', '.join(map(repr, ACCEL_SIGNALS))}, got "
                             f"{self.accel_signal!r}")
        c = self.accel_cutoff_hz
        if isinstance(c, bool) or not (isinstance(c, (int, float)) and math.isfinite(c) and 0 < c <= 1000):
            raise ValueError(f"accel_cutoff_hz must be in (0, 1000] Hz, got {c!r}")
        for f in fields(self):  # every other field: non-negative finite number(s), 1 or 3 (smc.check_gains)
            v = getattr(self, f.name)
            vals = v if isinstance(v, tuple) else (v,)
            if f.name != "accel_signal" and (len(vals) not in (1, 3) or not all(
                    isinstance(a, (int, float)) and not isinstance(a, bool) and math.isfinite(a) and a >= 0
                    for a in vals)):
                raise ValueError(f"HOSMC gain {f.name} must be non-negative finite number(s), got {v!r}")
        if not 0 < self.max_tilt_deg < 90:
            raise ValueError(f"max_tilt_deg must be in (0, 90), got {self.max_tilt_deg}")
        if not 0 <= self.thrust_reserve_fraction < 0.5:
            raise ValueError(f"thrust_reserve_fraction must be in [0, 0.5), got {self.thrust_reserve_fraction}")
        if not 0 <= self.yaw_margin_fraction <= 1:
            raise ValueError(f"yaw_margin_fraction must be in [0, 1], got {self.yaw_margin_fraction}")


#: The choices of ``HOSMCGains.accel_signal``.
ACCEL_SIGNALS = ("measured", "lowpass", "model", "complementary")


#: Lead of the attitude setpoint over the desired attitude, per rad/s of desired angle rate [s]:
#: 1 / MC_ROLL_P = 1 / MC_PITCH_P, PX4's attitude gain (6.5, its default and the built-in SITL's).
#: Offboard ``attitude`` interface only (``position_loop``); direct runs never see it.
ATTITUDE_SETPOINT_LEAD_S = 1.0 / 6.5


@jitable
def _hold(x, xdot, lo, hi, xp):
    """Conditional integration: zero a derivative that pushes a state further past a bound."""
    return xp.where(((x >= hi) & (xdot > 0.0)) | ((x <= lo) & (xdot < 0.0)), 0.0 * xdot, xdot)


#: ``HOSMCGains.accel_signal`` as the number the laws take.
_SIGNAL_CODES = {"measured": 0, "lowpass": 1, "model": 2, "complementary": 3}


@jitable
def _lowpass(lp, u, dt, omega):
    """First-order low-pass of the 3-vector ``u``, exact for a sample held over dt:
    ``y += (1 - exp(-omega dt)) (u - y)``; ``lp`` = (started 1.0 / 0.0, y); the first
    sample initialises it. Returns the new ``lp``."""
    ready, y0, y1, y2 = lp
    if not ready > 0.0:
        return (1.0, u[0] + 0.0, u[1] + 0.0, u[2] + 0.0)
    if dt > 0.0:
        k = 1.0 - math.exp(-omega * dt)
        return (1.0, y0 + k * (u[0] - y0), y1 + k * (u[1] - y1), y2 + k * (u[2] - y2))
    return (1.0, y0, y1, y2)


# -- the laws, on plain numbers (floats, or (N,) arrays): the one source of the HOSMC ---------
@jitable
def hosmc_position(k, T, phi_des, theta_des, Tdot, phidot_des, thetadot_des, lp, dt, state: State,
                   ref: Reference, integrate, rates):
    """(9)–(20): ``(T, phi_des, theta_des, psi_des, Tdot, phidot_des, thetadot_des, lp, surfaces)``.

    ``k``: lambda x y z, k_S, k_sgnS, k_sgnSd, k_Sd (x y z each), eta_S, eta_Sd (x y z each),
    m, g, the accel-signal code (:data:`_SIGNAL_CODES`), the low-pass cut-off [rad/s], the
    limits flag (1.0 / 0.0), T bounds [N], tilt, lead [rad], rate bound [rad/s]. States
    ``T, phi_des, theta_des`` are advanced over ``dt`` with the derivatives of the previous
    call when ``integrate`` (Fig. 2); ``lp``: the low-pass state of :func:`_lowpass`;
    ``rates``: the measured Euler rates (6) (:func:`hosmc_update` computes them once for both parts).
    """
    (lam_x, lam_y, lam_z, kx1, ky1, kz1, kx2, ky2, kz2, kx3, ky3, kz3, kx4, ky4, kz4, nsx, nsy, nsz, ndx, ndy, ndz,
     m, g, signal, omega, has_lim, t_lo, t_hi, tilt, lead, rate) = k
    acc = state.acceleration_m_s2
    if acc is None and signal != 2.0:
        raise ValueError("the HOSMC needs the measured acceleration (State.acceleration_m_s2; or "
                         "gains.accel_signal = 'model')")
    phi, theta, psi = state.euler_rad
    xp = backend(phi)
    # Integrate the position-part states with the derivatives of the previous call (Fig. 2).
    if integrate and dt > 0.0:
        T = T + dt * Tdot
        phi_des = phi_des + dt * phidot_des
        theta_des = theta_des + dt * thetadot_des
    phi_lo = phi_hi = theta_lo = theta_hi = phi
    if has_lim > 0.0:
        # Clamp the integrated inputs: T to its range, the desired angles to the tilt
        # limit and to a band around the achieved attitude (tracking anti-windup of the
        # cascade: the desired attitude cannot run away from a torque-limited vehicle).
        T = xp.clip(T, t_lo, t_hi)
        phi_lo, phi_hi = xp.clip(phi - lead, -tilt, tilt), xp.clip(phi + lead, -tilt, tilt)
        theta_lo, theta_hi = xp.clip(theta - lead, -tilt, tilt), xp.clip(theta + lead, -tilt, tilt)
        phi_des = xp.clip(phi_des, phi_lo, phi_hi)
        theta_des = xp.clip(theta_des, theta_lo, theta_hi)
    x, y, z = state.position_m
    vx, vy, vz = state.velocity_m_s
    if signal == 0.0:
        ax, ay, az = acc
    elif signal == 1.0:
        lp = _lowpass(lp, acc, dt, omega)
        ax, ay, az = lp[1], lp[2], lp[3]
    else:  # "model": a = R e3 T / m - g e3 with the measured attitude (body FLU -> world ENU)
        qw, qx, qy, qz = state.attitude_q
        t2m = 2.0 * T / m
        ax, ay, az = (qx * qz + qw * qy) * t2m, (qy * qz - qw * qx) * t2m, (0.5 - (qx * qx + qy * qy)) * t2m - g
        if signal == 3.0:  # + the low-passed (measured - model)
            lp = _lowpass(lp, (acc[0] - ax, acc[1] - ay, acc[2] - az), dt, omega)
            ax, ay, az = ax + lp[1], ay + lp[2], az + lp[3]
    rx, ry, rz = ref.position_m
    rvx, rvy, rvz = ref.velocity_m_s
    rax, ray, raz = ref.acceleration_m_s2
    rjx, rjy, rjz = ref.jerk_m_s3  # Vxddot_des, Vyddot_des, Vzddot_des of (18), (20), (15)
    phidot, thetadot, _ = rates  # (6)
    c_phi, s_phi = xp.cos(phi), xp.sin(phi)
    c_th, s_th = xp.cos(theta), xp.sin(theta)
    # x, y in the frame of the measured heading: (M2) holds there exactly.
    c_psi, s_psi = xp.cos(psi), xp.sin(psi)
    ex, ey = c_psi * (rx - x) + s_psi * (ry - y), -s_psi * (rx - x) + c_psi * (ry - y)
    evx = c_psi * (rvx - vx) + s_psi * (rvy - vy)
    evy = -s_psi * (rvx - vx) + c_psi * (rvy - vy)
    eax = c_psi * (rax - ax) + s_psi * (ray - ay)
    eay = -s_psi * (rax - ax) + c_psi * (ray - ay)
    rax_h, ray_h = c_psi * rax + s_psi * ray, -s_psi * rax + c_psi * ray
    rjx_h, rjy_h = c_psi * rjx + s_psi * rjy, -s_psi * rjx + c_psi * rjy
    T_div = xp.maximum(T, 1e-3 * m * g)  # (18), (20) divide by T (kept > 0, spec A-13)

    # Altitude channel.
    S_z = (rvz - vz) + lam_z * (rz - z)  # (9)
    Sd_z = (raz - az) + lam_z * (rvz - vz)  # (10), measured Vzdot
    zddot_model = -g + (T / m) * c_th * c_phi  # model acceleration in (15)
    Tdot = m / (c_phi * c_th) * (T * thetadot * s_th * c_phi / m + T * phidot * c_th * s_phi / m  # (15) [CORR C-1]
                                 + lam_z * (raz - zddot_model)
                                 + kz1 * S_z + kz2 * switch(S_z, nsz, xp) + kz3 * switch(Sd_z, ndz, xp)
                                 + kz4 * Sd_z + rjz)  # + Vzddot_des
    if has_lim > 0.0:
        Tdot = _hold(T, Tdot, t_lo, t_hi, xp)

    # x channel (pitch).
    S_x = evx + lam_x * ex  # (17)
    Sd_x = eax + lam_x * evx  # (17), dS_x/dt with the measured acceleration
    xddot_model = (T / m) * c_phi * s_th
    thetadot_des = m / (T_div * c_phi * c_th) * (  # (18)
        -Tdot * c_phi * s_th / m - T * (-s_phi) * phidot * s_th / m
        + lam_x * (rax_h - xddot_model)
        + kx1 * S_x + kx2 * switch(S_x, nsx, xp) + kx3 * switch(Sd_x, ndx, xp) + kx4 * Sd_x
        + rjx_h)  # + Vxddot_des

    # y channel (roll).
    S_y = evy + lam_y * ey  # (19)
    Sd_y = eay + lam_y * evy  # (19), dS_y/dt with the measured acceleration
    yddot_model = -(T / m) * s_phi
    phidot_des = m / (T_div * c_phi) * (  # (20)
        -Tdot * s_phi / m - lam_y * (ray_h - yddot_model) - ky1 * S_y
        - ky2 * switch(S_y, nsy, xp) - ky3 * switch(Sd_y, ndy, xp) - ky4 * Sd_y
        - rjy_h)  # - Vyddot_des
    if has_lim > 0.0:
        thetadot_des = _hold(theta_des, xp.clip(thetadot_des, -rate, rate), theta_lo, theta_hi, xp)
        phidot_des = _hold(phi_des, xp.clip(phidot_des, -rate, rate), phi_lo, phi_hi, xp)
    return (T, phi_des, theta_des, ref.yaw_rad, Tdot, phidot_des, thetadot_des, lp,
            (S_x, Sd_x, S_y, Sd_y, S_z, Sd_z))


@jitable
def hosmc_attitude(k, tau_phi, tau_theta, tau_psi, taudot_phi, taudot_theta, taudot_psi, dt, state: State, T,
                   phi_des, theta_des, psi_des, phidot_des, thetadot_des, integrate, rates):
    """(21)–(26): ``(tau_phi, tau_theta, tau_psi, taudot_phi, taudot_theta, taudot_psi, surfaces)``.

    ``k``: lambda phi theta psi, k_S, k_sgnS, k_Sd, k_sgnSd, eta_S, eta_Sd (phi theta psi
    each), Ixx, Iyy, Izz, the limits flag, yaw margin fraction, F_max, arm, yaw moment ratio.
    The torques are advanced over ``dt`` with the previous call's rates when ``integrate``;
    ``rates``: the measured Euler rates (6).
    """
    (lam_phi, lam_theta, lam_psi, k1f, k1t, k1p, k2f, k2t, k2p, k3f, k3t, k3p, k4f, k4t, k4p,
     nsf, nst, nsp, ndf, ndt, ndp, ixx, iyy, izz, has_lim, yaw_margin, f_max, arm, cyaw) = k
    alpha = state.angular_acceleration_rad_s2
    if alpha is None:
        raise ValueError("the HOSMC needs the measured angular acceleration (State.angular_acceleration_rad_s2)")
    phi, theta, psi = state.euler_rad
    xp = backend(phi)
    if integrate and dt > 0.0:
        tau_phi = tau_phi + dt * taudot_phi
        tau_theta = tau_theta + dt * taudot_theta
        tau_psi = tau_psi + dt * taudot_psi
    bf = bt = bp = T
    if has_lim > 0.0:
        bf, bt, bp = motor_torque_limits(f_max, arm, cyaw, T, tau_psi, yaw_margin)
        tau_phi, tau_theta, tau_psi = xp.clip(tau_phi, -bf, bf), xp.clip(tau_theta, -bt, bt), xp.clip(tau_psi, -bp, bp)
    pdot, qdot, rdot = alpha
    p, q, r = state.body_rates_rad_s
    phidot, thetadot, psidot = rates  # (6)
    # Model angular accelerations, eq (2) without disturbance, also in the gyroscopic terms.
    pdot_m = tau_phi / ixx + (iyy - izz) / ixx * q * r
    qdot_m = tau_theta / iyy + (izz - ixx) / iyy * r * p
    rdot_m = tau_psi / izz + (ixx - iyy) / izz * p * q
    # Roll.
    S_phi = (phidot_des - phidot) + lam_phi * (phi_des - phi)  # (21)
    Sd_phi = (0.0 - pdot) + lam_phi * (phidot_des - phidot)  # dS_phi/dt, phiddot ~ pdot (measured)
    taudot_phi = ixx * (-(qdot_m * r + q * rdot_m) * (iyy - izz) / ixx  # (22), phidddot_des = 0
                        + lam_phi * (0.0 - pdot_m)  # (phiddot_des = 0)
                        + k1f * S_phi + k2f * switch(S_phi, nsf, xp) + k3f * Sd_phi + k4f * switch(Sd_phi, ndf, xp))
    # Pitch.
    S_theta = (thetadot_des - thetadot) + lam_theta * (theta_des - theta)  # (23)
    Sd_theta = (0.0 - qdot) + lam_theta * (thetadot_des - thetadot)
    taudot_theta = iyy * (-(rdot_m * p + r * pdot_m) * (izz - ixx) / iyy  # (24)
                          + lam_theta * (0.0 - qdot_m)
                          + k1t * S_theta + k2t * switch(S_theta, nst, xp) + k3t * Sd_theta
                          + k4t * switch(Sd_theta, ndt, xp))
    # Yaw (psidot_des = 0).
    e_psi = xp.wrap_pi(psi_des - psi)
    S_psi = (0.0 - psidot) + lam_psi * e_psi  # (25)
    Sd_psi = (0.0 - rdot) + lam_psi * (0.0 - psidot)
    taudot_psi = izz * (-(pdot_m * q + p * qdot_m) * (ixx - iyy) / izz  # (26) [CORR C-2: K_psi2, K_psi4]
                        + lam_psi * (0.0 - rdot_m)
                        + k1p * S_psi + k2p * switch(S_psi, nsp, xp) + k3p * Sd_psi + k4p * switch(Sd_psi, ndp, xp))
    if has_lim > 0.0:
        taudot_phi = _hold(tau_phi, taudot_phi, -bf, bf, xp)
        taudot_theta = _hold(tau_theta, taudot_theta, -bt, bt, xp)
        taudot_psi = _hold(tau_psi, taudot_psi, -bp, bp, xp)
    return (tau_phi, tau_theta, tau_psi, taudot_phi, taudot_theta, taudot_psi,
            (S_phi, Sd_phi, S_theta, Sd_theta, S_psi, Sd_psi))


@jitable
def hosmc_update(k, mem, t, state: State, ref: Reference):
    """Direct mode, one sampled call: ``(T, tau_phi, tau_theta, tau_psi, mem, surfaces)``.

    ``k`` = (position, attitude constants) of :func:`hosmc_position`, :func:`hosmc_attitude`;
    ``mem`` = (T, phi_des, theta_des, tau_phi, tau_theta, tau_psi, Tdot, phidot_des,
    thetadot_des, taudot_phi, taudot_theta, taudot_psi, t_prev_pos, t_prev_att, the low-pass
    state (4)); surfaces: (S_x, Sd_x, S_y, Sd_y, S_z, Sd_z, S_phi, Sd_phi, S_theta, Sd_theta,
    S_psi, Sd_psi).
    """
    kpos, katt = k
    (T, phi_des, theta_des, tau_phi, tau_theta, tau_psi, Tdot, phidot_des, thetadot_des, taudot_phi, taudot_theta,
     taudot_psi, t_pos, t_att, lp0, lp1, lp2, lp3) = mem
    phi, theta, _ = state.euler_rad
    p, q, r = state.body_rates_rad_s
    rates = euler_rates_from_body_rates(phi, theta, p, q, r)  # (6), once for both parts
    T, phi_des, theta_des, psi_des, Tdot, phidot_des, thetadot_des, lp, sp = hosmc_position(
        kpos, T, phi_des, theta_des, Tdot, phidot_des, thetadot_des, (lp0, lp1, lp2, lp3), t - t_pos, state, ref, True,
        rates)
    tau_phi, tau_theta, tau_psi, taudot_phi, taudot_theta, taudot_psi, sa = hosmc_attitude(
        katt, tau_phi, tau_theta, tau_psi, taudot_phi, taudot_theta, taudot_psi, t - t_att, state, T, phi_des,
        theta_des, psi_des, phidot_des, thetadot_des, True, rates)
    mem = (T, phi_des, theta_des, tau_phi, tau_theta, tau_psi, Tdot, phidot_des, thetadot_des, taudot_phi,
           taudot_theta, taudot_psi, t, t, lp[0], lp[1], lp[2], lp[3])
    return T, tau_phi, tau_theta, tau_psi, mem, sp + sa


@jitable
def hosmc_continuous(k, mem, t, state: State, ref: Reference):
    """Continuous time, one evaluation (studies/continuous.py: at every RK4 stage):
    ``(T, tau_phi, tau_theta, tau_psi, mem, surfaces, dx)``, the laws (9)–(26) at the states
    of Fig. 2 ``mem[0:6]`` = (T, phi_des, theta_des, tau_phi, tau_theta, tau_psi) without
    integrating them (the anti-windup clamps them, as in :func:`hosmc_update`), and ``dx``
    their rates (Tdot, phidot_des, thetadot_des, taudot_phi, taudot_theta, taudot_psi).
    ``k``, ``mem``, surfaces: as :func:`hosmc_update`'s."""
    kpos, katt = k
    (T, phi_des, theta_des, tau_phi, tau_theta, tau_psi, Tdot, phidot_des, thetadot_des, taudot_phi, taudot_theta,
     taudot_psi, t_pos, t_att, lp0, lp1, lp2, lp3) = mem
    phi, theta, _ = state.euler_rad
    p, q, r = state.body_rates_rad_s
    rates = euler_rates_from_body_rates(phi, theta, p, q, r)  # (6), once for both parts
    T, phi_des, theta_des, psi_des, Tdot, phidot_des, thetadot_des, lp, sp = hosmc_position(
        kpos, T, phi_des, theta_des, Tdot, phidot_des, thetadot_des, (lp0, lp1, lp2, lp3), t - t_pos, state, ref, False,
        rates)
    tau_phi, tau_theta, tau_psi, taudot_phi, taudot_theta, taudot_psi, sa = hosmc_attitude(
        katt, tau_phi, tau_theta, tau_psi, taudot_phi, taudot_theta, taudot_psi, t - t_att, state, T, phi_des,
        theta_des, psi_des, phidot_des, thetadot_des, False, rates)
    mem = (T, phi_des, theta_des, tau_phi, tau_theta, tau_psi, Tdot, phidot_des, thetadot_des, taudot_phi,
           taudot_theta, taudot_psi, t, t, lp[0], lp[1], lp[2], lp[3])
    return (T, tau_phi, tau_theta, tau_psi, mem, sp + sa,
            (Tdot, phidot_des, thetadot_des, taudot_phi, taudot_theta, taudot_psi))


@jitable
def hosmc_state_output(k, mem):
    """The applied inputs at the states ``mem`` (spec §4.6 step 1, no algebraic loop):
    ``(T, tau_phi, tau_theta, tau_psi)``, with saturating motors (the limits flag of ``k``)
    T within its bounds and the torques within what the motors give at that T (the clamps
    :func:`hosmc_position`, :func:`hosmc_attitude` apply). ``k``, ``mem``: as :func:`hosmc_update`'s."""
    kpos, katt = k
    T, tau_phi, tau_theta, tau_psi = mem[0], mem[3], mem[4], mem[5]
    if kpos[25] > 0.0:  # the limits flag; then the T bounds (26, 27) and the motors (katt 25-28)
        xp = backend(T)
        T = xp.clip(T, kpos[26], kpos[27])
        bf, bt, bp = motor_torque_limits(katt[26], katt[27], katt[28], T, tau_psi, katt[25])
        tau_phi, tau_theta, tau_psi = xp.clip(tau_phi, -bf, bf), xp.clip(tau_theta, -bt, bt), xp.clip(tau_psi, -bp, bp)
    return T, tau_phi, tau_theta, tau_psi


def _euler_rates(state: State) -> tuple:
    """The measured Euler rates (6) of ``state``."""
    return euler_rates_from_body_rates(state.euler_rad[0], state.euler_rad[1], *state.body_rates_rad_s)


_SURFACES = ("S_x", "Sd_x", "S_y", "Sd_y", "S_z", "Sd_z", "S_phi", "Sd_phi", "S_theta", "Sd_theta", "S_psi",
             "Sd_psi")


class HOSMCController:
    """Design I (spec §4): ``update`` returns a Wrench of the integrated inputs; the two parts
    are separable (``position_loop`` -> T and desired attitude, ``attitude_loop`` -> torques).

    ``thrust_max_N``: the collective-thrust limit of saturating motors (switches the
    anti-windup on); ``None`` for the thesis's ideal actuators.
    """

    name = "hosmc"
    interfaces = ("direct", "attitude", "rates")
    telemetry_needs = ("position", "velocity", "attitude", "body_rates", "acceleration", "angular_acceleration")
    #: The law of one sampled call (what the compiled kernels run).
    law = staticmethod(hosmc_update)
    #: The law of one continuous-time evaluation and the applied inputs at the states before it
    #: (``evaluate``, ``state_output``; the compiled continuous loop).
    continuous_law = staticmethod(hosmc_continuous)
    continuous_output = staticmethod(hosmc_state_output)

    def __init__(self, params: QuadrotorParams, gains: HOSMCGains = HOSMCGains(),
                 thrust_max_N: Optional[float] = None) -> None:
        self.params = params
        self.gains = gains
        self.thrust_max_N = thrust_max_N
        g = gains
        self._accel_signal = g.accel_signal
        self._accel_omega = 2.0 * math.pi * g.accel_cutoff_hz  # lowpass cut-off [rad/s]
        if g.accel_signal == "model":  # the model's acceleration alone needs no IMU
            self.telemetry_needs = tuple(n for n in HOSMCController.telemetry_needs if n != "acceleration")
        self._pos = tuple(triple(v) for v in (g.lambda_pos, g.k_S_pos, g.k_sgnS_pos, g.k_sgnSd_pos, g.k_Sd_pos,
                                              g.eta_S_pos, g.eta_Sd_pos))
        self._att = tuple(triple(v) for v in (g.lambda_att, g.k_S_att, g.k_sgnS_att, g.k_Sd_att, g.k_sgnSd_att,
                                              g.eta_S_att, g.eta_Sd_att))
        self._tilt_max = math.radians(g.max_tilt_deg)
        self._lead_max = math.radians(g.max_attitude_lead_deg)
        self._rate_max = math.radians(g.max_attitude_rate_deg_s)
        if thrust_max_N is not None:
            r = g.thrust_reserve_fraction
            self._t_bounds = (r * thrust_max_N, (1.0 - r) * thrust_max_N)
        t_lo, t_hi = self._t_bounds if thrust_max_N is not None else (0.0, 0.0)
        lim = 0.0 if thrust_max_N is None else 1.0
        self._kpos = sum(self._pos, ()) + (
            float(params.mass_kg), float(params.g_m_s2), float(_SIGNAL_CODES[g.accel_signal]), self._accel_omega, lim,
            t_lo, t_hi, self._tilt_max, self._lead_max, self._rate_max)
        self._katt = sum(self._att, ()) + (
            float(params.Ixx_kg_m2), float(params.Iyy_kg_m2), float(params.Izz_kg_m2), lim,
            float(g.yaw_margin_fraction), float(params.motor_force_max_N), float(params.arm_length_m),
            float(params.yaw_moment_ratio_m))
        self.reset(None, 0.0)

    def reset(self, state: Optional[State], t: float) -> None:
        """Integrator states (spec §4.6, A-13): T = m g, desired angles = measured, torques 0."""
        zero = 0.0 * state.position_m[0] if state is not None else 0.0
        self.T = zero + self.params.mass_kg * self.params.g_m_s2
        phi0, theta0 = (state.euler_rad[0], state.euler_rad[1]) if state is not None else (zero, zero)
        self.phi_des, self.theta_des = zero + phi0, zero + theta0
        self.tau_phi = self.tau_theta = self.tau_psi = zero
        self.Tdot = self.phidot_des = self.thetadot_des = zero
        self.taudot_phi = self.taudot_theta = self.taudot_psi = zero
        self._t_prev_pos = self._t_prev_att = t
        # "lowpass", "complementary": the filter's state (started?, world acceleration), set by the first sample
        self._lp = (0.0, zero, zero, zero)
        self._surf = dict.fromkeys(_SURFACES, zero)

    # -- logging --------------------------------------------------------------------------
    def lyapunov_z(self):
        """Eq (13) of the altitude channel at the last update.

        ``L = 1/2 K_z1 S_z^2 + K_z2 |S_z| + 1/2 (dS_z/dt)^2`` with sign(); with sat (eta > 0)
        the middle term is ``K_z2 (|S| - eta ln(1 + |S|/eta))``, whose derivative is
        ``K_z2 sat(S) dS/dt`` (so that (14)–(16) hold with sat in place of sign).
        """
        k1, k2, eta = self._pos[1][2], self._pos[2][2], self._pos[5][2]
        s, sd = self._surf["S_z"], self._surf["Sd_z"]
        a = abs(s) if not isinstance(s, np.ndarray) else np.abs(s)
        log = np.log1p if isinstance(s, np.ndarray) else math.log1p
        middle = a - eta * log(a / eta) if eta > 0.0 else a
        return 0.5 * k1 * s * s + k2 * middle + 0.5 * sd * sd

    def internals(self) -> dict:
        """Sliding surfaces, integrated states and L_z (13) of the last update (names <= 10 chars)."""
        out = dict(self._surf)
        out.update(T=self.T, phi_des=self.phi_des, theta_des=self.theta_des, tau_phi=self.tau_phi,
                   tau_theta=self.tau_theta, tau_psi=self.tau_psi, Tdot=self.Tdot, phidot_des=self.phidot_des,
                   thetadot_d=self.thetadot_des, L_z=self.lyapunov_z())
        return out

    # -- the compiled kernels' view (studies/compiled.py) -----------------------------------
    def kernel_constants(self) -> tuple:
        """``k`` of :func:`hosmc_update`: the gains and vehicle constants, plain floats."""
        return (tuple(float(v) for v in self._kpos), tuple(float(v) for v in self._katt))

    def kernel_memory(self) -> tuple:
        """``mem`` of :func:`hosmc_update`: the states of Fig. 2, their rates, the times of the
        last calls and the low-pass state."""
        return (self.T, self.phi_des, self.theta_des, self.tau_phi, self.tau_theta, self.tau_psi, self.Tdot,
                self.phidot_des, self.thetadot_des, self.taudot_phi, self.taudot_theta, self.taudot_psi,
                self._t_prev_pos, self._t_prev_att) + tuple(self._lp)

    def set_kernel_memory(self, mem) -> None:
        (self.T, self.phi_des, self.theta_des, self.tau_phi, self.tau_theta, self.tau_psi, self.Tdot,
         self.phidot_des, self.thetadot_des, self.taudot_phi, self.taudot_theta, self.taudot_psi,
         self._t_prev_pos, self._t_prev_att) = mem[:14]
        self._lp = tuple(mem[14:18])

    # -- position part: (9)-(20) ---------------------------------------------------------
    def _position(self, t: float, state: State, ref: Reference, integrate: bool = True, rates=None):
        rates = rates or _euler_rates(state)
        (self.T, self.phi_des, self.theta_des, psi_des, self.Tdot, self.phidot_des, self.thetadot_des, self._lp,
         surf) = hosmc_position(self._kpos, self.T, self.phi_des, self.theta_des, self.Tdot, self.phidot_des,
                                self.thetadot_des, self._lp, t - self._t_prev_pos, state, ref, integrate, rates)
        self._t_prev_pos = t
        self._surf.update(zip(_SURFACES[:6], surf))
        return self.T, self.phi_des, self.theta_des, psi_des, self.phidot_des, self.thetadot_des

    # -- attitude part: (21)-(26) --------------------------------------------------------
    def _attitude(self, t: float, state: State, T, phi_des, theta_des, psi_des, phidot_des, thetadot_des,
                  integrate: bool = True, rates=None):
        rates = rates or _euler_rates(state)
        (self.tau_phi, self.tau_theta, self.tau_psi, self.taudot_phi, self.taudot_theta, self.taudot_psi,
         surf) = hosmc_attitude(self._katt, self.tau_phi, self.tau_theta, self.tau_psi, self.taudot_phi,
                                self.taudot_theta, self.taudot_psi, t - self._t_prev_att, state, T, phi_des,
                                theta_des, psi_des, phidot_des, thetadot_des, integrate, rates)
        self._t_prev_att = t
        self._surf.update(zip(_SURFACES[6:], surf))
        return self.tau_phi, self.tau_theta, self.tau_psi

    # -- the contract -------------------------------------------------------------------
    def update(self, t: float, state: State, reference: Reference) -> Wrench:
        """Direct mode: the integrated T [N] and torques tau [N m] (U_phi = tau_phi, ...)."""
        T, tau_phi, tau_theta, tau_psi, mem, surf = hosmc_update((self._kpos, self._katt), self.kernel_memory(), t,
                                                                 state, reference)
        self.set_kernel_memory(mem)
        self.set_kernel_info(t, surf)
        return Wrench(T, (tau_phi, tau_theta, tau_psi))

    def set_kernel_info(self, t: float, info) -> None:
        """What a law call reports besides its memory: the sliding surfaces."""
        self._surf.update(zip(_SURFACES, info))

    # -- continuous time (studies.continuous): the same laws, the states integrated outside ----
    def internal_state(self) -> tuple:
        """The integrator states of Fig. 2: (T, phi_des, theta_des, tau_phi, tau_theta, tau_psi)."""
        return (self.T, self.phi_des, self.theta_des, self.tau_phi, self.tau_theta, self.tau_psi)

    def set_internal_state(self, x) -> None:
        self.T, self.phi_des, self.theta_des, self.tau_phi, self.tau_theta, self.tau_psi = x

    def state_output(self) -> Wrench:
        """The applied inputs, which are states (spec §4.6 step 1: no algebraic loop): what
        ``evaluate`` will return at the current states, known before it runs, so that the
        acceleration it reads can be computed from them."""
        T, tau_phi, tau_theta, tau_psi = hosmc_state_output((self._kpos, self._katt), self.internal_state())
        return Wrench(T, (tau_phi, tau_theta, tau_psi))

    def evaluate(self, t: float, state: State, reference: Reference) -> Wrench:
        """The laws at the current states, without integrating them: ``update`` minus its
        explicit-Euler step (:func:`hosmc_continuous`); ``internal_derivative`` then gives
        their rates (15)–(26)."""
        T, tau_phi, tau_theta, tau_psi, mem, surf, self._dx = hosmc_continuous(
            (self._kpos, self._katt), self.kernel_memory(), t, state, reference)
        self.set_kernel_memory(mem)
        self.set_kernel_info(t, surf)
        return Wrench(T, (tau_phi, tau_theta, tau_psi))

    def internal_derivative(self) -> tuple:
        """(Tdot, phidot_des, thetadot_des, taudot_phi, taudot_theta, taudot_psi) at the last ``evaluate``."""
        return self._dx

    def position_loop(self, t: float, state: State, reference: Reference) -> AttitudeTarget:
        """Offboard ``attitude`` interface: T and the integrated desired attitude, with the
        desired angle rates (18), (20) as the body-rate feed-forward.

        An attitude-only setpoint carries no rates (PX4 ignores the feed-forward with the
        attitude), and PX4's attitude loop, ``rate_sp = P (attitude_sp - attitude)``, would
        make the vehicle lag the integrated ``phi_des, theta_des`` by ``phidot_des / P``,
        while (18), (20) assume the vehicle turns at ``phidot_des, thetadot_des``. The
        attitude sent therefore leads the desired one by ``ATTITUDE_SETPOINT_LEAD_S`` times
        the desired rates, so that PX4 commands ``P (phi_des - phi) + phidot_des`` [ADD]
        (measured: docs/design1.md, "Through MAVLink"). ``attitude_loop`` removes the lead
        again, so the ``rates`` interface tracks ``phi_des, theta_des`` themselves.
        """
        T, phi_d, theta_d, psi_d, phidot_d, thetadot_d = self._position(t, state, reference)
        lead = ATTITUDE_SETPOINT_LEAD_S
        phi_q, theta_q = phi_d + lead * phidot_d, theta_d + lead * thetadot_d
        rates = body_rates_from_euler_rates(phi_q, theta_q, phidot_d, thetadot_d, 0.0 * phidot_d)
        return AttitudeTarget(T, quaternion_from_euler(phi_q, theta_q, psi_d), rates)

    def attitude_loop(self, t: float, state: State, target: AttitudeTarget) -> Wrench:
        """The attitude part alone, (21)–(26): integrated torques that track ``target`` (its
        body-rate feed-forward carries the desired angle rates; the attitude lead of
        ``position_loop`` is taken off again)."""
        phi_q, theta_q, psi_d = euler_from_quaternion(*target.attitude_q)
        phidot_d, thetadot_d, _ = euler_rates_from_body_rates(phi_q, theta_q, *target.body_rates_ff_rad_s)
        lead = ATTITUDE_SETPOINT_LEAD_S
        phi_d, theta_d = phi_q - lead * phidot_d, theta_q - lead * thetadot_d
        torque = self._attitude(t, state, target.thrust_N, phi_d, theta_d, psi_d, phidot_d, thetadot_d)
        return Wrench(target.thrust_N, torque)
