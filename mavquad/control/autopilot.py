"""The autopilot's own position controller, as a baseline beside the thesis controllers (issue 22).

Accuracy against an autopilot's estimate is bounded by the estimate itself (PX4 SIH's GNSS
estimate wanders by decimetres), so the yardstick is "does a thesis controller fly as well as
the autopilot flies itself, on the same boot?". This controller is the other side of that
comparison: it computes nothing. Its "output" is the reference itself, which the bridge sends
as SET_POSITION_TARGET_LOCAL_NED (``interface = "position"``, ``mavquad/link/setpoints.py``)
for the autopilot's own position loop to fly — PX4's mc_pos_control in OFFBOARD, ArduCopter's
position controller in GUIDED, the built-in SITL's emulated mc_pos_control. Take-off,
pre-stream, safety watch, hand-back, tlog and metrics are the bridge's, as for every controller.

It has no gains of its own (they are the autopilot's parameters: PX4 MPC_XY_P, MPC_XY_VEL_*,
ArduCopter PSC_*), no direct form (there are no torques) and no in-process form without an
autopilot: ``mavquad sim --interface position`` flies it on the emulated PX4.
"""

from __future__ import annotations

from mavquad.control.types import Reference, State


class AutopilotController:
    """The reference, handed to the autopilot's position controller unchanged (thesis frame,
    relative to the offboard origin; the bridge converts it to absolute LOCAL_NED)."""

    name = "autopilot"
    interfaces = ("position",)
    telemetry_needs = ()

    def __init__(self, params=None) -> None:
        self.params = params  # the vehicle is the autopilot's: kept only for a uniform constructor

    def reset(self, state: State, t: float) -> None:
        """Nothing to reset: the autopilot's position loop keeps its own memory."""

    def position_loop(self, t: float, state: State, reference: Reference) -> Reference:
        """The setpoint is the reference (position, velocity and acceleration feed-forward, yaw)."""
        return reference

    update = position_loop
