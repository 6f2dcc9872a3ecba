"""The low-altitude turbulence of MIL-F-8785C §3.7.2.3 / MIL-HDBK-1797 (pure numbers).

One source for the built-in simulator's Dryden model (``sitl.world.wind.SteadyTurbulentWind``),
the mission file's ``[wind] turbulence`` names and the mapping onto ArduPilot's SITL wind
(``mavquad.link.sim_wind``).
"""

from __future__ import annotations

FT_M = 0.3048
KT_M_S = 0.514444
#: MIL-F-8785C §3.7.2.3 (Fig. 11): the wind speed at 20 ft of the low-altitude intensities.
TURBULENCE_W20_M_S = {"none": 0.0, "light": 15.0 * KT_M_S, "moderate": 30.0 * KT_M_S, "severe": 45.0 * KT_M_S}
#: The low-altitude model holds from 10 ft to 1000 ft; outside, the nearest bound is used.
LOW_ALTITUDE_MIN_M = 10.0 * FT_M
LOW_ALTITUDE_MAX_M = 1000.0 * FT_M


def dryden_low_altitude(height_m: float, w20_m_s: float) -> dict:
    """MIL-F-8785C §3.7.2.3 (h in feet, 10 <= h <= 1000): L_w = h,
    L_u = L_v = h / (0.177 + 0.000823 h)^1.2; sigma_w = 0.1 W20,
    sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4. Returns metres and m/s.

    At 10 ft with W20 = 15 kt (light): L_u = 23.05 m, L_w = 3.05 m, sigma_u = 1.515 m/s,
    sigma_w = 0.772 m/s."""
    h_ft = min(max(height_m, LOW_ALTITUDE_MIN_M), LOW_ALTITUDE_MAX_M) / FT_M
    k = 0.177 + 0.000823 * h_ft
    sigma_w = 0.1 * w20_m_s
    L_uv = h_ft / k ** 1.2 * FT_M
    return {"L_u_m": L_uv, "L_v_m": L_uv, "L_w_m": h_ft * FT_M,
            "sigma_u_m_s": sigma_w / k ** 0.4, "sigma_v_m_s": sigma_w / k ** 0.4, "sigma_w_m_s": sigma_w}
