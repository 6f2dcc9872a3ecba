"""The emulated PX4 autopilot, one module per PX4 module under PX4's names (see README.md).

Pure: no sockets, no clocks, no files; PX4's frames (LOCAL_NED, body FRD) throughout. May
import ``mavquad``'s basic modules (frames, vehicle, link.param_encoding) and pymavlink's
constants; nothing from ``sitl.world``, ``sitl.mavlink`` or the studies.
"""
