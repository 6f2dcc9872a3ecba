"""Trajectories: references as pure functions of time (DESIGN.md, "Update (turn 3)").

A trajectory is an object with ``duration_s`` and ``reference(t_s) -> Reference`` (position,
velocity, acceleration, yaw; thesis frame ENU, z up, SI units), ``t_s`` counted from the
trajectory's own start. Before 0 it holds its start point at rest, after ``duration_s`` its end
point at rest. ``sample(t_s_array) -> (p, v, a)`` gives the same numbers for an array of times
(``(n, 3)`` arrays), which the feasibility check and the tests use. No I/O, no clock: plain
numbers and numpy.

* :class:`Circle` -- a horizontal circle of radius ``r`` about ``centre``, ``turns`` turns of
  period ``T``, from the phase ``phase_rad`` (the start point is ``centre + r (cos, sin, 0)``).
* :class:`FigureEight` -- the lemniscate of Gerono ``x = A sin(theta)``,
  ``y = (A / 2) sin(2 theta)`` about ``centre``, one loop pair per period; it starts at the
  centre (the crossing point).
* :class:`MinimumJerk` -- a smooth path through timed waypoints: the minimum-jerk spline
  (piecewise quintic, C4 at the interior waypoints, at rest at both ends).

Circle and figure-8 run on a phase ``theta(t)`` whose rate ramps up from 0 to ``2 pi / T``
over ``ramp_s`` with the smoothstep ``3 tau^2 - 2 tau^3`` (and down again at the end), so
velocity and acceleration are continuous from a hover into the trajectory and back; with
``ramp_s = 0`` the phase rate is constant and the reference starts tangentially at full
speed (a velocity step).
"""

from __future__ import annotations

import math
from typing import Sequence, Tuple

import numpy as np

from mavquad.control.types import Reference


def _phase(t, ramp_s: float, omega: float, total_rad: float, duration_s: float):
    """``(theta, theta_dot, theta_ddot, theta_dddot)`` at the times ``t`` (array) of the ramped phase.

    Ramp-in, tau = t / ramp_s in [0, 1]: theta_dot = omega s(tau), s = 3 tau^2 - 2 tau^3,
    theta = omega ramp_s (tau^3 - tau^4 / 2), theta_ddot = omega 6 tau (1 - tau) / ramp_s,
    theta_dddot = omega 6 (1 - 2 tau) / ramp_s^2. Cruise: theta = omega ramp_s / 2 + omega (t - ramp_s).
    Ramp-out: the ramp-in mirrored, theta(t) = total - theta_in(duration - t). Total angle:
    omega (duration - ramp_s). Outside [0, duration] the phase holds, at rest (without a ramp
    the rate steps from 0 to omega at t = 0, the tangential start, and back at the end).
    """
    t_raw = np.asarray(t, dtype=float)
    t = np.clip(t_raw, 0.0, duration_s)
    outside = (t_raw < 0.0) | (t_raw > duration_s)  # at rest before and after
    if ramp_s <= 0.0:
        thd = np.where(outside, 0.0, omega)
        return omega * t, thd, np.zeros_like(t), np.zeros_like(t)

    def ramp_in(u):
        tau = u / ramp_s
        return (omega * ramp_s * (tau ** 3 - 0.5 * tau ** 4), omega * (3 * tau ** 2 - 2 * tau ** 3),
                omega * 6.0 * tau * (1.0 - tau) / ramp_s, omega * 6.0 * (1.0 - 2.0 * tau) / ramp_s ** 2)

    th, thd, thdd, thddd = np.empty_like(t), np.empty_like(t), np.empty_like(t), np.empty_like(t)
    a = t < ramp_s
    b = t > duration_s - ramp_s
    c = ~(a | b)
    th[a], thd[a], thdd[a], thddd[a] = ramp_in(t[a])
    th[c] = omega * (0.5 * ramp_s + (t[c] - ramp_s))
    thd[c], thdd[c], thddd[c] = omega, 0.0, 0.0
    p, pd, pdd, pddd = ramp_in(duration_s - t[b])
    th[b], thd[b], thdd[b], thddd[b] = total_rad - p, pd, -pdd, pddd
    thd[outside], thdd[outside], thddd[outside] = 0.0, 0.0, 0.0
    return th, thd, thdd, thddd


class _Periodic:
    """Shared parts of the phase-driven trajectories (circle, figure-8)."""

    kind = ""

    def __init__(self, centre_m: Sequence[float], period_s: float, turns: float, ramp_s: float,
                 yaw_rad: float) -> None:
        if not (period_s > 0 and turns > 0 and ramp_s >= 0):
            raise ValueError(f"{self.kind}: period_s > 0, turns > 0 and ramp_s >= 0 needed, got "
                             f"{period_s!r}, {turns!r}, {ramp_s!r}")
        if ramp_s > turns * period_s:
            raise ValueError(f"{self.kind}: ramp_s = {ramp_s:g} s is longer than the {turns:g} turns "
                             f"({turns * period_s:g} s)")
        self.centre_m = tuple(float(v) for v in centre_m)
        self.period_s, self.turns, self.ramp_s = float(period_s), float(turns), float(ramp_s)
        self.yaw_rad = float(yaw_rad)
        self.omega_rad_s = 2.0 * math.pi / self.period_s
        self.total_rad = 2.0 * math.pi * self.turns
        #: turns periods at full speed, plus half a ramp at each end (see _phase)
        self.duration_s = self.turns * self.period_s + self.ramp_s

    def phase(self, t):
        return _phase(t, self.ramp_s, self.omega_rad_s, self.total_rad, self.duration_s)

    def sample(self, t_s) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(p, v, a) at the times ``t_s``, each (n, 3)."""
        return self.evaluate(t_s)[:3]

    def jerk(self, t_s) -> np.ndarray:
        """da/dt at the times ``t_s``, (n, 3)."""
        return self.evaluate(t_s)[3]

    def reference(self, t_s: float) -> Reference:
        p, v, a, j = self.evaluate(np.array([t_s], dtype=float))
        return Reference(tuple(p[0].tolist()), tuple(v[0].tolist()), tuple(a[0].tolist()), self.yaw_rad,
                         tuple(j[0].tolist()))

    @property
    def start_m(self) -> tuple:
        return tuple(self.sample(np.zeros(1))[0][0].tolist())


class Circle(_Periodic):
    """p = c + r (cos(phi0 + theta), sin(phi0 + theta), 0); v = r theta_dot (-sin, cos, 0);
    a = r theta_ddot (-sin, cos, 0) - r theta_dot^2 (cos, sin, 0); jerk
    j = r (theta_dddot - theta_dot^3) (-sin, cos, 0) - 3 r theta_dot theta_ddot (cos, sin, 0). At
    full speed |v| = 2 pi r / T and |a| = 4 pi^2 r / T^2, pointing at the centre."""

    kind = "circle"

    def __init__(self, centre_m, radius_m: float, period_s: float, turns: float = 1.0, ramp_s: float = 0.0,
                 phase_rad: float = 0.0, yaw_rad: float = 0.0) -> None:
        if not radius_m > 0:
            raise ValueError(f"circle: radius_m must be > 0, got {radius_m!r}")
        super().__init__(centre_m, period_s, turns, ramp_s, yaw_rad)
        self.radius_m, self.phase_rad = float(radius_m), float(phase_rad)

    def evaluate(self, t_s):
        """(p, v, a, j) at the times ``t_s``, each (n, 3)."""
        th, thd, thdd, thddd = self.phase(t_s)
        ang = self.phase_rad + th
        c, s, r = np.cos(ang), np.sin(ang), self.radius_m
        z = np.zeros_like(th)
        cx, cy, cz = self.centre_m
        p = np.column_stack([cx + r * c, cy + r * s, cz + z])
        v = np.column_stack([-r * thd * s, r * thd * c, z])
        a = np.column_stack([-r * thdd * s - r * thd ** 2 * c, r * thdd * c - r * thd ** 2 * s, z])
        tang, norm = r * (thddd - thd ** 3), 3.0 * r * thd * thdd
        j = np.column_stack([-tang * s - norm * c, tang * c - norm * s, z])
        return p, v, a, j


class FigureEight(_Periodic):
    """Lemniscate of Gerono about c: x = A sin(theta), y = (A / 2) sin(2 theta);
    v = theta_dot (A cos(theta), A cos(2 theta)); a = theta_ddot (A cos(theta), A cos(2 theta))
    + theta_dot^2 (-A sin(theta), -2 A sin(2 theta)); j = theta_dddot (A cos, A cos 2)
    + 3 theta_dot theta_ddot (-A sin, -2 A sin 2) - theta_dot^3 (A cos, 4 A cos 2).
    ``half_length_m`` = A: the figure spans 2A along x and A along y."""

    kind = "figure8"

    def __init__(self, centre_m, half_length_m: float, period_s: float, turns: float = 1.0, ramp_s: float = 0.0,
                 yaw_rad: float = 0.0) -> None:
        if not half_length_m > 0:
            raise ValueError(f"figure8: half_length_m must be > 0, got {half_length_m!r}")
        super().__init__(centre_m, period_s, turns, ramp_s, yaw_rad)
        self.half_length_m = float(half_length_m)

    def evaluate(self, t_s):
        """(p, v, a, j) at the times ``t_s``, each (n, 3)."""
        th, thd, thdd, thddd = self.phase(t_s)
        A = self.half_length_m
        s1, c1, s2, c2 = np.sin(th), np.cos(th), np.sin(2 * th), np.cos(2 * th)
        z = np.zeros_like(th)
        cx, cy, cz = self.centre_m
        p = np.column_stack([cx + A * s1, cy + 0.5 * A * s2, cz + z])
        v = np.column_stack([thd * A * c1, thd * A * c2, z])
        a = np.column_stack([thdd * A * c1 - thd ** 2 * A * s1, thdd * A * c2 - 2.0 * thd ** 2 * A * s2, z])
        j = np.column_stack([A * (thddd * c1 - 3.0 * thd * thdd * s1 - thd ** 3 * c1),
                             A * (thddd * c2 - 6.0 * thd * thdd * s2 - 4.0 * thd ** 3 * c2), z])
        return p, v, a, j


class MinimumJerk:
    """The minimum-jerk path through ``points_m[i]`` at ``times_s[i]`` (times_s[0] = 0, increasing).

    Minimising the integral of |jerk|^2 with the positions fixed at the knots gives, by the
    Euler-Lagrange equation p^(6) = 0, a quintic per segment with the 1st to 4th derivatives
    continuous at the interior knots; here the path is at rest (v = a = 0) at both ends
    (Flash & Hogan 1985; with one segment it is the classic 10 tau^3 - 15 tau^4 + 6 tau^5).
    The 6n coefficients per axis are one linear solve at construction.
    """

    kind = "minimum_jerk"

    def __init__(self, points_m: Sequence[Sequence[float]], times_s: Sequence[float], yaw_rad: float = 0.0) -> None:
        P = np.asarray(points_m, dtype=float)
        T = np.asarray(times_s, dtype=float)
        if P.ndim != 2 or P.shape[1] != 3 or len(P) < 2 or T.shape != (len(P),):
            raise ValueError("minimum_jerk: needs at least 2 points of 3 numbers and one time per point")
        if T[0] != 0.0 or not np.all(np.diff(T) > 0):
            raise ValueError("minimum_jerk: times_s must start at 0 and increase")
        self.points_m, self.times_s, self.yaw_rad = P, T, float(yaw_rad)
        self.duration_s = float(T[-1])
        self.start_m = tuple(P[0].tolist())
        h = np.diff(T)
        n = len(h)
        # unknowns: c[i, k] (segment i, power k of the local time u = t - T[i], k = 0..5)
        A = np.zeros((6 * n, 6 * n))
        B = np.zeros((6 * n, 3))
        row = 0

        def deriv_row(i, u, d):  # the d-th derivative of segment i's polynomial at u
            r = np.zeros(6 * n)
            for k in range(d, 6):
                r[6 * i + k] = math.factorial(k) / math.factorial(k - d) * u ** (k - d)
            return r

        for i in range(n):  # positions at both ends of each segment
            A[row], B[row] = deriv_row(i, 0.0, 0), P[i]
            row += 1
            A[row], B[row] = deriv_row(i, h[i], 0), P[i + 1]
            row += 1
        for i in range(n - 1):  # C4 at the interior knots
            for d in range(1, 5):
                A[row] = deriv_row(i, h[i], d) - deriv_row(i + 1, 0.0, d)
                row += 1
        for d in (1, 2):  # at rest at both ends
            A[row] = deriv_row(0, 0.0, d)
            row += 1
            A[row] = deriv_row(n - 1, h[-1], d)
            row += 1
        self.coefficients = np.linalg.solve(A, B).reshape(n, 6, 3)

    def sample(self, t_s) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(p, v, a) at the times ``t_s``, each (n, 3)."""
        return self.evaluate(t_s)[:3]

    def jerk(self, t_s) -> np.ndarray:
        """da/dt at the times ``t_s``, (n, 3)."""
        return self.evaluate(t_s)[3]

    def evaluate(self, t_s):
        """(p, v, a, j) at the times ``t_s``, each (n, 3); at rest outside [0, duration]."""
        t = np.clip(np.asarray(t_s, dtype=float), 0.0, self.duration_s)
        i = np.clip(np.searchsorted(self.times_s, t, side="right") - 1, 0, len(self.coefficients) - 1)
        u = (t - self.times_s[i])[:, None]
        c = self.coefficients[i]  # (m, 6, 3)
        p = c[:, 0] + u * (c[:, 1] + u * (c[:, 2] + u * (c[:, 3] + u * (c[:, 4] + u * c[:, 5]))))
        v = c[:, 1] + u * (2 * c[:, 2] + u * (3 * c[:, 3] + u * (4 * c[:, 4] + u * 5 * c[:, 5])))
        a = 2 * c[:, 2] + u * (6 * c[:, 3] + u * (12 * c[:, 4] + u * 20 * c[:, 5]))
        j = 6 * c[:, 3] + u * (24 * c[:, 4] + u * 60 * c[:, 5])
        raw = np.asarray(t_s, dtype=float)
        rest = (raw >= self.duration_s) | (raw < 0.0)  # at rest before and at the end (exactly)
        v[rest], a[rest], j[rest] = 0.0, 0.0, 0.0
        return p, v, a, j

    def reference(self, t_s: float) -> Reference:
        p, v, a, j = self.evaluate(np.array([t_s], dtype=float))
        return Reference(tuple(p[0].tolist()), tuple(v[0].tolist()), tuple(a[0].tolist()), self.yaw_rad,
                         tuple(j[0].tolist()))


class Scheduled:
    """A trajectory that begins at mission time ``start_s``: ``reference(t)`` is the
    trajectory's at ``t - start_s`` (its start point at rest before)."""

    def __init__(self, trajectory, start_s: float) -> None:
        self.trajectory, self.start_s = trajectory, float(start_s)
        self.end_s = self.start_s + trajectory.duration_s

    def reference(self, t_s: float) -> Reference:
        return self.trajectory.reference(t_s - self.start_s)


def peak_demand(trajectory, g_m_s2: float, samples_per_s: float = 200.0, max_samples: int = 200_000) -> dict:
    """The trajectory's peak demands on the vehicle, from its acceleration sampled densely.

    The thrust direction the trajectory needs is f = a + g e_z (per unit mass, (M1) solved for
    the desired attitude as the position laws do, (C10)); its tilt is atan2(|f_xy|, f_z) and the
    thrust m |f|. Returns ``peak_acceleration_m_s2`` (max |a|), ``peak_tilt_deg``,
    ``peak_specific_thrust_m_s2`` (max |f|), ``min_vertical_m_s2`` (min f_z: below 0 the rotors
    would have to pull down) and the time of the peak tilt.
    """
    n = int(min(max_samples, max(2, math.ceil(trajectory.duration_s * samples_per_s) + 1)))
    t = np.linspace(0.0, trajectory.duration_s, n)
    _, _, a = trajectory.sample(t)
    f = a + np.array([0.0, 0.0, g_m_s2])
    horiz = np.hypot(f[:, 0], f[:, 1])
    tilt = np.degrees(np.arctan2(horiz, f[:, 2]))
    k = int(np.argmax(tilt))
    return {"peak_acceleration_m_s2": float(np.linalg.norm(a, axis=1).max()),
            "peak_tilt_deg": float(tilt[k]), "peak_tilt_t_s": float(t[k]),
            "peak_specific_thrust_m_s2": float(np.linalg.norm(f, axis=1).max()),
            "min_vertical_m_s2": float(f[:, 2].min())}
