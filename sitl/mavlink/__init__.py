"""The SITL's MAVLink endpoint, split as PX4's mavlink module (see README.md): ``main`` (links,
clocks, the server), ``receiver`` (incoming messages, command handlers), ``parameters`` (the
parameter protocol), ``streams`` (telemetry). May import ``sitl.px4``, ``sitl.vehicle`` and
``mavquad``'s basic modules; nothing from the studies.
"""
