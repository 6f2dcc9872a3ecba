"""A controller of your own, flown by `mavquad fly`: a plain PD position loop (docs/howto/controller.md).

    python docs/howto/examples/pd_controller.py docs/howto/examples/pd_waypoint.toml --out runs/pd

Registers the controller under the name "pd" (what the mission's [controller] name says),
then runs the `mavquad fly` command line in this process: every option of `mavquad fly` works.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass

from mavquad.control.types import AttitudeTarget, Reference, State
from mavquad.frames import quaternion_from_euler
from mavquad.mission import ControllerEntry, register_controller
from mavquad.vehicle import QuadrotorParams


@dataclass(frozen=True)
class PDGains:
    """The mission's [controller.gains] keys: each field, its default, its units."""

    kp: tuple = (4.0, 4.0, 4.0)  # 1/s^2, per axis x, y, z
    kd: tuple = (3.0, 3.0, 3.0)  # 1/s
    max_tilt_deg: float = 30.0


class PDController:
    """Desired acceleration a = kp (r - p) + kd (v_r - v) + g z; thrust m |a| along a, yaw held."""

    name = "pd"
    interfaces = ("attitude",)  # the autopilot tracks our attitude and thrust
    telemetry_needs = ()  # position, velocity, attitude and body rates are enough

    def __init__(self, params: QuadrotorParams, gains: PDGains, thrust_max_N=None):
        self.params, self.gains = params, gains
        self.thrust_max_N = thrust_max_N or params.thrust_max_N

    def reset(self, state: State, t: float) -> None:
        pass  # no memory: nothing to reset

    def position_loop(self, t: float, state: State, reference: Reference) -> AttitudeTarget:
        g, m = self.params.g_m_s2, self.params.mass_kg
        a = [kp * (r - p) + kd * (vr - v) + ar
             for kp, kd, r, p, vr, v, ar in zip(self.gains.kp, self.gains.kd, reference.position_m,
                                                 state.position_m, reference.velocity_m_s,
                                                 state.velocity_m_s, reference.acceleration_m_s2)]
        a[2] = max(a[2] + g, 0.1 * g)  # never ask to fall faster than 0.9 g
        horizontal = math.hypot(a[0], a[1])
        limit = math.tan(math.radians(self.gains.max_tilt_deg)) * a[2]
        if horizontal > limit:  # tilt limit: shrink the horizontal part
            a[0], a[1] = a[0] * limit / horizontal, a[1] * limit / horizontal
        norm = math.sqrt(a[0] ** 2 + a[1] ** 2 + a[2] ** 2)
        # body z (FLU) along a, at yaw 0 (ZYX): z_B = (cos(phi) sin(theta), -sin(phi), cos(phi) cos(theta))
        theta = math.atan2(a[0], a[2])
        phi = math.atan2(-a[1], math.hypot(a[0], a[2]))
        thrust = min(m * norm, self.thrust_max_N)
        return AttitudeTarget(thrust, tuple(quaternion_from_euler(phi, theta, reference.yaw_rad)))


def make_pd(params, gains, thrust_max_N=None, adaptation_freeze_s=None) -> PDController:
    return PDController(params, gains, thrust_max_N)


register_controller(ControllerEntry("pd", PDGains, PDController.interfaces, make_pd))

if __name__ == "__main__":
    from mavquad.cli import main

    sys.exit(main(["fly", *sys.argv[1:]]))
