"""An offboard mission script with mavquad's Python API: the thesis PID flies a square.

Against any PX4 (a real one, PX4 SITL, or `mavquad sitl` in another terminal):

    python missions/examples/offboard_api.py --url udpin:0.0.0.0:14540

Without --url it starts the built-in SITL in this process, in lockstep (no other terminal
needed). The tlog of the flight goes to --tlog. Prints a JSON summary; exit 0 on success.
On an error or Ctrl-C the `with` block hands control back to the autopilot (Hold).
"""

from __future__ import annotations

import argparse
import json
import math
import sys

from mavquad.control.pid import PIDController
from mavquad.offboard import Offboard, SafetyAbort
from mavquad.link.connection import LinkError
from mavquad.tlog import TlogWriter
from mavquad.vehicle import THESIS_QUADROTOR


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--url", default=None, help="pymavlink connection string (default: built-in SITL)")
    p.add_argument("--tlog", default="runs/offboard_api/flight.tlog")
    p.add_argument("--side", type=float, default=1.0, help="square side [m]")
    args = p.parse_args()
    if args.url is None:
        from sitl.mavlink.main import SitlConfig, SitlServer
        from sitl.vehicle import SitlVehicle

        server = SitlServer(SitlVehicle(), SitlConfig(links=[], clock="lockstep"))
        connect = dict(transport=server.open_loopback(), lockstep=True)
    else:
        connect = dict(url=args.url)
    corners = [(args.side, 0.0, 0.0), (args.side, args.side, 0.0), (0.0, args.side, 0.0), (0.0, 0.0, 0.0)]
    errors = []
    try:
        with TlogWriter(args.tlog) as tlog, Offboard(tlog=tlog, **connect) as ob:
            ob.arm()
            ob.takeoff(2.5)
            ob.start(PIDController(THESIS_QUADROTOR, thrust_max_N=THESIS_QUADROTOR.thrust_max_N), "attitude")
            for corner in corners:
                state = ob.fly_to(corner, hold_s=2.0, acceptance_radius_m=0.15)
                errors.append(math.dist(state.position_m, corner))
            ob.land()
            disarmed = not ob.telemetry.armed
    except (LinkError, SafetyAbort) as e:
        print(f"offboard_api: error: {e}", file=sys.stderr)
        return 1
    print(json.dumps({"ok": disarmed, "corner_errors_m": [round(e, 3) for e in errors], "tlog": args.tlog}))
    return 0 if disarmed else 1


if __name__ == "__main__":
    sys.exit(main())
