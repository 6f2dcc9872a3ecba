"""A flown trajectory as time series: what metrics and plots read.

One record type for every source of a flight (the direct simulator now; a tlog read back
later), so the same metric and the same figure serve a simulation and a real flight.
All arrays are in the thesis frame (ENU world, FLU body, ZYX Euler), SI units.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class FlightRecord:
    """Time series of one flight, sampled at ``t_s`` (K samples).

    ``motor_forces_N`` are the forces the motors actually produced (after limits and lag);
    ``wind_force_N`` the world-frame disturbance force at the centre of mass (zeros when
    there is none). ``reference_position_m`` is the waypoint being flown at each sample.
    """

    t_s: np.ndarray  # (K,)
    position_m: np.ndarray  # (K, 3)
    velocity_m_s: np.ndarray  # (K, 3)
    euler_rad: np.ndarray  # (K, 3): roll phi, pitch theta, yaw psi
    body_rates_rad_s: np.ndarray  # (K, 3): p, q, r
    reference_position_m: np.ndarray  # (K, 3)
    motor_forces_N: np.ndarray  # (K, 4): F1..F4
    motor_speeds_rad_s: np.ndarray  # (K, 4)
    wind_force_N: np.ndarray  # (K, 3)
    meta: dict = field(default_factory=dict)  # controller, gains, dt, wind name, status ...

    ARRAYS = ("t_s", "position_m", "velocity_m_s", "euler_rad", "body_rates_rad_s",
              "reference_position_m", "motor_forces_N", "motor_speeds_rad_s", "wind_force_N")

    def __len__(self) -> int:
        return len(self.t_s)

    def save_npz(self, path: Path) -> None:
        np.savez_compressed(path, meta=json.dumps(self.meta),
                            **{k: getattr(self, k) for k in self.ARRAYS})

    @classmethod
    def load_npz(cls, path: Path) -> "FlightRecord":
        with np.load(path, allow_pickle=False) as d:
            return cls(**{k: d[k] for k in cls.ARRAYS}, meta=json.loads(str(d["meta"])))

    def save_csv(self, path: Path) -> None:
        """One row per sample, one named column per scalar series."""
        cols, names = [self.t_s[:, None]], ["t_s"]
        for key, labels in (("position_m", ("x", "y", "z")), ("velocity_m_s", ("vx", "vy", "vz")),
                            ("euler_rad", ("phi", "theta", "psi")), ("body_rates_rad_s", ("p", "q", "r")),
                            ("reference_position_m", ("x_ref", "y_ref", "z_ref")),
                            ("motor_forces_N", ("F1", "F2", "F3", "F4")),
                            ("motor_speeds_rad_s", ("w1", "w2", "w3", "w4")),
                            ("wind_force_N", ("Wx", "Wy", "Wz"))):
            cols.append(getattr(self, key))
            names.extend(labels)
        np.savetxt(path, np.hstack(cols), delimiter=",", header=",".join(names), comments="",
                   fmt="%.9g")
