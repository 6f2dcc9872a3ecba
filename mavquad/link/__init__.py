"""MAVLink: connection, autopilot flavour, telemetry -> State, setpoint encoding, handshakes.

Every byte through pymavlink; frames only through ``mavquad.frames``; each message decoded
in one place (``telemetry.py``). Nothing here imports ``sitl``.
"""
