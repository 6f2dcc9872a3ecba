"""Frames: the ONE place where attitude representations and thesis <-> MAVLink frames convert.

Thesis frame (controllers, physics): world ENU (x east, y north, z up), body FLU (x forward,
y left, z up), ZYX Euler angles (yaw psi, pitch theta, roll phi), ``R_BW = Rz(psi) Ry(theta)
Rx(phi)`` (spec §2.2). Quaternions are Hamilton, scalar first ``(w, x, y, z)``, rotating body
vectors into the world.

MAVLink side: local NED, body FRD, quaternions rotating FRD into NED, Euler (roll, pitch,
yaw) of FRD w.r.t. NED (yaw 0 = north, clockwise). Nothing else converts between the two.

Every function accepts Python floats or numpy arrays of shape ``(N,)`` per component.
"""

from __future__ import annotations

import math

import numpy as np

from mavquad._xp import backend

# ---------------------------------------------------------------------------------------
# Thesis frame: Euler <-> quaternion, rotation matrix, Euler-rate kinematics (eq 6)
# ---------------------------------------------------------------------------------------


def quaternion_from_euler(phi, theta, psi):
    """ZYX Euler (roll, pitch, yaw) [rad] -> unit quaternion (w, x, y, z) of R_BW."""
    xp = backend(phi)
    cr, sr = xp.cos(0.5 * phi), xp.sin(0.5 * phi)
    cp, sp = xp.cos(0.5 * theta), xp.sin(0.5 * theta)
    cy, sy = xp.cos(0.5 * psi), xp.sin(0.5 * psi)
    return (cy * cp * cr + sy * sp * sr,
            cy * cp * sr - sy * sp * cr,
            cy * sp * cr + sy * cp * sr,
            sy * cp * cr - cy * sp * sr)


def euler_from_quaternion(qw, qx, qy, qz):
    """Unit quaternion (w, x, y, z) -> ZYX Euler (phi, theta, psi) [rad].

    phi, psi in (-pi, pi], theta in [-pi/2, pi/2] (clamped at the gimbal-lock boundary).
    """
    xp = backend(qw)
    phi = xp.atan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy))
    theta = xp.asin(xp.clip(2.0 * (qw * qy - qz * qx), -1.0, 1.0))
    psi = xp.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    return phi, theta, psi


def rotation_matrix_from_euler(phi, theta, psi):
    """R_BW of spec §2.2 as a 3x3 nested tuple (rows), body -> world."""
    xp = backend(phi)
    cf, sf = xp.cos(phi), xp.sin(phi)
    ct, st = xp.cos(theta), xp.sin(theta)
    cs, ss = xp.cos(psi), xp.sin(psi)
    return ((ct * cs, sf * st * cs - cf * ss, cf * st * cs + sf * ss),
            (ct * ss, sf * st * ss + cf * cs, cf * st * ss - sf * cs),
            (-st, sf * ct, cf * ct))


def rotation_matrix_from_quaternion(qw, qx, qy, qz):
    """R_BW (body -> world) of a unit quaternion, as a 3x3 nested tuple (rows)."""
    return ((1.0 - 2.0 * (qy * qy + qz * qz), 2.0 * (qx * qy - qw * qz), 2.0 * (qx * qz + qw * qy)),
            (2.0 * (qx * qy + qw * qz), 1.0 - 2.0 * (qx * qx + qz * qz), 2.0 * (qy * qz - qw * qx)),
            (2.0 * (qx * qz - qw * qy), 2.0 * (qy * qz + qw * qx), 1.0 - 2.0 * (qx * qx + qy * qy)))


def euler_rates_from_body_rates(phi, theta, p, q, r):
    """Eq (6): (phidot, thetadot, psidot) from body rates (p, q, r). Singular at theta = ±pi/2."""
    xp = backend(phi)
    sf, cf = xp.sin(phi), xp.cos(phi)
    ct = xp.cos(theta)
    tt = xp.sin(theta) / ct
    return (p + (sf * q + cf * r) * tt, cf * q - sf * r, (sf * q + cf * r) / ct)


def body_rates_from_euler_rates(phi, theta, phidot, thetadot, psidot):
    """Inverse of eq (6): body rates (p, q, r) from ZYX Euler rates."""
    xp = backend(phi)
    sf, cf = xp.sin(phi), xp.cos(phi)
    st, ct = xp.sin(theta), xp.cos(theta)
    return (phidot - st * psidot, cf * thetadot + sf * ct * psidot, -sf * thetadot + cf * ct * psidot)


# ---------------------------------------------------------------------------------------
# Quaternion helpers
# ---------------------------------------------------------------------------------------


def quaternion_multiply(a, b):
    """Hamilton product a ⊗ b of (w, x, y, z) tuples: apply b first, then a."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def quaternion_conjugate(qw, qx, qy, qz):
    """Conjugate = inverse rotation for a unit quaternion."""
    return qw, -qx, -qy, -qz


def quaternion_normalize(qw, qx, qy, qz):
    """Unit quaternion, or ``None`` if the norm is < 1e-6 or not finite (no usable attitude).

    Garbage in (e.g. a zero quaternion from a fresh MAVLink message) must not become an
    arbitrary attitude, so floats get ``None`` for the caller to reject. Arrays cannot
    return ``None`` per row: invalid rows become NaN in all four components.
    """
    if not isinstance(qw, np.ndarray):  # floats (backend() inlined: every control step asks)
        n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        if not (math.isfinite(n) and n >= 1e-6):
            return None
        return qw / n, qx / n, qy / n, qz / n
    n = np.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    ok = np.isfinite(n) & (n >= 1e-6)
    inv = np.where(ok, 1.0 / np.where(ok, n, 1.0), np.nan)
    return qw * inv, qx * inv, qy * inv, qz * inv


def quaternion_rotate(qw, qx, qy, qz, vx, vy, vz):
    """Rotate vector v by unit quaternion q (v' = q v q*), e.g. body -> world."""
    # R_BW of rotation_matrix_from_quaternion, written out (the same expressions, so the same
    # bits): no nested tuples for what runs twice per lockstep step
    return ((1.0 - 2.0 * (qy * qy + qz * qz)) * vx + (2.0 * (qx * qy - qw * qz)) * vy
            + (2.0 * (qx * qz + qw * qy)) * vz,
            (2.0 * (qx * qy + qw * qz)) * vx + (1.0 - 2.0 * (qx * qx + qz * qz)) * vy
            + (2.0 * (qy * qz - qw * qx)) * vz,
            (2.0 * (qx * qz - qw * qy)) * vx + (2.0 * (qy * qz + qw * qx)) * vy
            + (1.0 - 2.0 * (qx * qx + qy * qy)) * vz)


# ---------------------------------------------------------------------------------------
# Thesis (ENU / FLU) <-> MAVLink (NED / FRD)
# ---------------------------------------------------------------------------------------


def position_enu_to_ned(x, y, z):
    """World ENU (east, north, up) -> NED (north, east, down): swap x/y, negate z."""
    return y, x, -z


def position_ned_to_enu(n, e, d):
    """World NED -> ENU. The map is its own inverse."""
    return e, n, -d


# Any world-frame free vector (velocity, acceleration, force) converts like a position: the
# ENU and NED origins coincide, so the frame change is the same linear map.
velocity_enu_to_ned = position_enu_to_ned
velocity_ned_to_enu = position_ned_to_enu
vector_enu_to_ned = position_enu_to_ned
vector_ned_to_enu = position_ned_to_enu


def body_flu_to_frd(x, y, z):
    """Body FLU -> FRD (rotation of pi about body x): negate y and z. Its own inverse."""
    return x, -y, -z


def body_frd_to_flu(x, y, z):
    """Body FRD -> FLU: negate y and z."""
    return x, -y, -z


def body_rates_flu_to_frd(p, q, r):
    """Body rates are body vectors: (p, q, r)_FLU -> (p, -q, -r)_FRD."""
    return p, -q, -r


def body_rates_frd_to_flu(p, q, r):
    """(p, q, r)_FRD -> (p, -q, -r)_FLU."""
    return p, -q, -r


_S = math.sqrt(0.5)


def quaternion_enu_flu_to_ned_frd(qw, qx, qy, qz):
    """Attitude q_ENU_FLU (thesis) -> q_NED_FRD (MAVLink ATTITUDE_QUATERNION convention).

    q_NED_FRD = q_NED_ENU ⊗ q_ENU_FLU ⊗ q_FLU_FRD with q_NED_ENU = (0, s, s, 0) (pi about
    (1,1,0)/sqrt2, maps ENU components to NED) and q_FLU_FRD = (0, 1, 0, 0) (pi about x),
    s = sqrt(1/2). Written out, and with the overall sign flipped (q and -q are the same
    rotation) so that the level thesis vehicle facing east, (1, 0, 0, 0), maps to
    s * (1, 0, 0, 1) = yaw +90 deg in NED. The sign of w is not normalised: w may be < 0.
    """
    s = _S
    return s * (qw + qz), s * (qx + qy), s * (qx - qy), s * (qw - qz)


def quaternion_ned_frd_to_enu_flu(qw, qx, qy, qz):
    """q_NED_FRD (MAVLink) -> q_ENU_FLU (thesis); the exact inverse, sign included.

    q_ENU_FLU = q_ENU_NED ⊗ q_NED_FRD ⊗ q_FRD_FLU: both outer factors are their own
    rotation inverses, so the closed form is the same as the forward map.
    """
    s = _S
    return s * (qw + qz), s * (qx + qy), s * (qx - qy), s * (qw - qz)


def _wrap_pi(a):
    """Angle wrapped to (-pi, pi] (MAVLink yaw range), floats or arrays."""
    if isinstance(a, np.ndarray):
        return math.pi - np.remainder(math.pi - a, 2.0 * math.pi)
    r = math.remainder(a, 2.0 * math.pi)
    return math.pi if r == -math.pi else r


def euler_thesis_to_mavlink(phi, theta, psi):
    """Thesis ZYX (phi, theta, psi) of FLU w.r.t. ENU -> MAVLink (roll, pitch, yaw) of FRD w.r.t. NED.

    R_NED_FRD = T R_BW F with T = [[0,1,0],[1,0,0],[0,0,-1]], F = diag(1,-1,-1); conjugating
    each elementary rotation by T and moving T F = Rz(pi/2) through gives
    Rz(pi/2 - psi) Ry(-theta) Rx(phi). Hence roll = phi, pitch = -theta,
    yaw = wrap(pi/2 - psi) in (-pi, pi]; exact also at the gimbal lock (tests check it
    against the quaternion path).
    """
    return phi, -theta, _wrap_pi(0.5 * math.pi - psi)


def yaw_enu_to_ned(psi):
    """Thesis heading psi (x forward from east, counter-clockwise) -> MAVLink yaw (from north,
    clockwise), wrapped to (-pi, pi]: the yaw of :func:`euler_thesis_to_mavlink`."""
    return _wrap_pi(0.5 * math.pi - psi)


def euler_mavlink_to_thesis(roll, pitch, yaw):
    """MAVLink (roll, pitch, yaw) of FRD w.r.t. NED -> thesis (phi, theta, psi); psi in (-pi, pi]."""
    return roll, -pitch, _wrap_pi(0.5 * math.pi - yaw)


# ---------------------------------------------------------------------------------------
# LOCAL_NED <-> WGS-84 around a reference point (PX4's MapProjection, azimuthal equidistant)
# ---------------------------------------------------------------------------------------

EARTH_RADIUS_M = 6371000.0  # PX4 CONSTANTS_RADIUS_OF_EARTH


def geodetic_from_ned(north_m, east_m, ref_lat_deg, ref_lon_deg):
    """Local NED north/east [m] -> (lat, lon) [deg] around the reference (PX4 MapProjection::reproject)."""
    lat0, lon0 = math.radians(ref_lat_deg), math.radians(ref_lon_deg)
    x, y = north_m / EARTH_RADIUS_M, east_m / EARTH_RADIUS_M
    c = math.sqrt(x * x + y * y)
    if c < 1e-15:
        return ref_lat_deg, ref_lon_deg
    sin_c, cos_c = math.sin(c), math.cos(c)
    lat = math.asin(cos_c * math.sin(lat0) + x * sin_c * math.cos(lat0) / c)
    lon = lon0 + math.atan2(y * sin_c, c * math.cos(lat0) * cos_c - x * math.sin(lat0) * sin_c)
    return math.degrees(lat), math.degrees(lon)


def ned_from_geodetic(lat_deg, lon_deg, ref_lat_deg, ref_lon_deg):
    """(lat, lon) [deg] -> local NED (north, east) [m] around the reference (PX4 MapProjection::project)."""
    lat0, lon0 = math.radians(ref_lat_deg), math.radians(ref_lon_deg)
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    cos_d_lon = math.cos(lon - lon0)
    arg = max(-1.0, min(1.0, math.sin(lat0) * math.sin(lat) + math.cos(lat0) * math.cos(lat) * cos_d_lon))
    c = math.acos(arg)
    k = c / math.sin(c) if abs(c) > 1e-12 else 1.0
    north = k * (math.cos(lat0) * math.sin(lat) - math.sin(lat0) * math.cos(lat) * cos_d_lon) * EARTH_RADIUS_M
    east = k * math.cos(lat) * math.sin(lon - lon0) * EARTH_RADIUS_M
    return north, east
