"""The simulated world: rigid-body physics with motors and ground, and the wind (see README.md).

Thesis frame (world ENU, body FLU), SI units. May import ``mavquad``'s basic modules (frames,
vehicle, _xp); nothing from the emulated autopilot, the MAVLink endpoint or the studies.
"""
