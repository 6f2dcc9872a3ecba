"""A mission's ``[wind]`` on ArduPilot's SITL: its simulator wind parameters, set before the
flight and restored after.

ArduPilot's SITL (libraries/SITL/SITL.cpp) has SIM_WIND_SPD (m/s), SIM_WIND_DIR (true degrees
the wind comes FROM), SIM_WIND_TURB (m/s: the standard deviation of its random horizontal and
vertical gusts, SIM_Aircraft.cpp update_wind), SIM_WIND_DIR_Z (degrees from horizontal),
SIM_WIND_T (the height profile: 0 square law below SIM_WIND_T_ALT = 60 m, 1 none, 2 linear) and
SIM_WIND_TC (the time constant of wind changes). The same "steady + turbulence" case maps onto
them as :func:`ardupilot_sim_wind` says: the speed and direction as given, SIM_WIND_TURB = the
Dryden longitudinal intensity sigma_u at the mission's height, no height profile (the [wind]
speed is the wind at the flight height, as the built-in simulator takes it), no vertical
direction. The parameters exist only on a SITL build: a vehicle without SIM_WIND_SPD is refused.
"""

from __future__ import annotations

import logging

from mavquad.atmosphere import dryden_low_altitude
from mavquad.link.connection import LinkError

log = logging.getLogger("mavquad.link.sim_wind")

#: SIM_WIND_T: 1 = "none" (the wind at full strength at every height).
WIND_TYPE_NO_LIMIT = 1.0
#: Read to tell a SITL from a vehicle: a short wait, one retry (a SITL answers at once).
PROBE_TIMEOUT_S, PROBE_RETRIES = 1.0, 1


def ardupilot_sim_wind(wind) -> dict:
    """The SIM_WIND_* values for a mission's ``WindSpec`` (pure): see the module docstring."""
    sigma_u = dryden_low_altitude(wind.height_m, wind.w20_m_s)["sigma_u_m_s"]
    return {"SIM_WIND_SPD": float(wind.speed_m_s), "SIM_WIND_DIR": float(wind.from_deg),
            "SIM_WIND_TURB": float(sigma_u), "SIM_WIND_DIR_Z": 0.0, "SIM_WIND_T": WIND_TYPE_NO_LIMIT}


class SimWind:
    """``apply()`` reads the current SIM_WIND_* values and sets the mission's; ``restore()`` puts
    the read values back. Refuses (LinkError) a PX4, a vehicle without SIM_WIND_SPD (not a SITL),
    or a run without ``allow_param_change``."""

    def __init__(self, link, flavour: str, wind, allow_param_change: bool) -> None:
        self.link, self.flavour, self.wind = link, flavour, wind
        self.allow_param_change = allow_param_change
        self.values = ardupilot_sim_wind(wind)
        self.saved: dict = {}

    def apply(self) -> dict:
        if self.flavour != "ardupilot":
            raise LinkError("[wind] against a real autopilot sets ArduPilot SITL's SIM_WIND_* parameters; this "
                            f"vehicle is {self.flavour}, which has none (fly [wind] on the built-in SITL: no --connect)")
        try:
            self.link.param_get("SIM_WIND_SPD", timeout_s=PROBE_TIMEOUT_S, retries=PROBE_RETRIES)
        except LinkError:
            raise LinkError("[wind]: the vehicle has no SIM_WIND_SPD parameter: not a SITL. A mission's wind is "
                            "simulated, never set on a real vehicle: remove the [wind] table") from None
        if not self.allow_param_change:
            changes = ", ".join(f"{k} = {v:g}" for k, v in self.values.items())
            raise LinkError(f"[wind] sets the SITL's {changes}: let mavquad set (and afterwards restore) them "
                            "with --allow-param-change")
        for name in self.values:
            self.saved[name] = self.link.param_get(name)
        for name, value in self.values.items():
            got = self.link.param_set(name, value)
            if abs(got - value) > 1e-3 * max(1.0, abs(value)):
                self.restore()
                raise LinkError(f"the SITL did not accept {name} = {value:g} (it reports {got:g})")
        log.info("SITL wind set: %s (was %s)", self.values, self.saved)
        return dict(self.saved)

    def restore(self) -> bool:
        """Put back every value read by ``apply``; False (and a warning) where one could not be."""
        ok = True
        for name, value in self.saved.items():
            try:
                self.link.param_set(name, value)
            except LinkError as e:
                ok = False
                log.warning("could not restore %s = %g: %s", name, value, e)
        if self.saved and ok:
            log.info("SITL wind restored: %s", self.saved)
        return ok
