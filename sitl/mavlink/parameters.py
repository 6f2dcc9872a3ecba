"""The SITL's parameter protocol, as PX4's ``mavlink_parameters.cpp``: PARAM_REQUEST_LIST (the
list is paced out by :meth:`sitl.mavlink.streams.MavlinkStreams._emit_due`), PARAM_REQUEST_READ,
PARAM_SET, PARAM_VALUE. The values live in the autopilot's
:class:`sitl.px4.parameters.ParamStore`. A mixin of :class:`sitl.mavlink.main.SitlServer`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink

from sitl.px4.parameters import decode as param_decode

if TYPE_CHECKING:
    from sitl.mavlink.main import Link

M = mavlink


class MavlinkParameters:
    """The parameter protocol's handlers."""

    def _on_param_request_list(self, link: Link, msg) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            self.stats["wrong_target"] += 1
            return
        link.param_queue.extend(self.autopilot.params)

    def _on_param_request_read(self, link: Link, msg) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            self.stats["wrong_target"] += 1
            return
        params = self.autopilot.params
        name = msg.param_id if msg.param_index < 0 else params.name_at(msg.param_index)
        if name in params:
            self._send_param(link, name)

    def _on_param_set(self, link: Link, msg) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            self.stats["wrong_target"] += 1
            return
        params = self.autopilot.params
        name = msg.param_id
        if name not in params:
            self._warn_limited(link, f"Parameter {name} not found")
            return
        d = params.definition(name)
        if msg.param_type != d.mav_type:  # PX4 mavlink_parameters.cpp: INT32/INT32, REAL32/REAL32 only
            self._warn_limited(link, f"Param {name}: types mismatch")
            return
        value = param_decode(msg.param_type, msg.param_value)
        why = params.set(name, value)
        if why:  # the param protocol's "rejected": answer with the unchanged value
            self.send_statustext(M.MAV_SEVERITY_WARNING, f"Param set rejected: {why}")
        self._send_param(link, name)

    def _send_param(self, link: Link, name: str) -> None:
        params = self.autopilot.params
        d = params.definition(name)
        link.send(link.mav.param_value_encode(name.encode(), params.wire_value(name), d.mav_type,
                                              len(params), params.index(name)))
