"""The parameter protocol (mavlink.io "Parameter Protocol") over the table of autopilot/params.py.

PARAM_REQUEST_LIST streams every PARAM_VALUE (param_count = table size, param_index = position) to
the requester, PARAM_BURST at a time with PARAM_BURST_GAP_S between bursts (`tick` sends them); a
new request from the same address restarts its listing. PARAM_REQUEST_READ by index (param_index
>= 0) or by name (param_index = -1); an unknown one gets a STATUSTEXT and no PARAM_VALUE ("Read
Single Parameter"). PARAM_SET is always answered with a PARAM_VALUE broadcast on every endpoint
carrying the value in force: the old one when the set is refused (unknown values, NaN, inf, out of
range, not an integer for an INT32 parameter), with the reason in STATUSTEXT ("Write Parameters").

Types: MAV_PARAM_TYPE_INT32 for the *_CTRL law choices, MAV_PARAM_TYPE_REAL32 for the rest.
Integer encoding ("Parameter Encoding"): bytewise (spider_link.contract), and AUTOPILOT_VERSION
says so with MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE. The vehicle presents itself as
MAV_AUTOPILOT_PX4, and every PX4-aware client decodes INT32 parameters of a PX4 vehicle bytewise
(MAVProxy's handle_px4_param_value, MAVSDK's MavlinkParameterClient, QGroundControl), so C-cast
(the deprecated PARAM_FLOAT bit, ArduPilot's way) would show them garbage. On PARAM_SET the
declared param_type says how the value is encoded; for an INT32 parameter the two encodings cannot
be confused (0..2 bytewise are denormal floats, 1.0 and 2.0 as bits are above 1e9), so a C-cast
sender is understood too. A set takes effect at the next control step, bumplessly
(FlightStack.set_param says how).
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from spider_link.contract import decode_param, encode_param, is_int_param_type

from ..commander import FlightStack, Refused
from ..params import PARAM_SPECS, ParamError
from .transport import Reply, Transport

PARAM_BURST = 16             # PARAM_REQUEST_LIST: values per burst ...
PARAM_BURST_GAP_S = 0.005    # ... and the pause between bursts


class ParamState(enum.Enum):
    IDLE = "idle"
    LISTING = "listing"      # PARAM_REQUEST_LIST answers are going out


@dataclass
class Listing:
    reply: Reply
    next_index: int = 0


def param_name(raw) -> str:
    """A param_id field as text (pymavlink gives str or bytes, NUL-padded to 16)."""
    return (raw if isinstance(raw, str) else raw.decode(errors="replace")).rstrip("\x00")


class ParamProtocol:
    handles = frozenset({"PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"})

    def __init__(self, stack: FlightStack, transport: Transport):
        self.stack = stack
        self.transport = transport
        self.listings: list[Listing] = []
        self._last_burst_s = 0.0
        self._handlers = {"PARAM_REQUEST_LIST": self._on_request_list, "PARAM_REQUEST_READ": self._on_request_read,
                          "PARAM_SET": self._on_set}

    @property
    def state(self) -> ParamState:
        return ParamState.LISTING if self.listings else ParamState.IDLE

    def handle(self, msg, reply: Reply, now: float) -> None:
        self._handlers[msg.get_type()](msg, reply, now)

    def tick(self, now: float) -> None:
        if self.listings and now - self._last_burst_s >= PARAM_BURST_GAP_S:
            self._burst(now)

    def value_message(self, index: int):
        """PARAM_VALUE of parameter `index`, integers bytewise."""
        spec = PARAM_SPECS[index]
        wire = encode_param(float(self.stack.params.values[index]), spec.mav_type)
        return self.transport.mav.param_value_encode(spec.name.encode(), wire, spec.mav_type, len(PARAM_SPECS), index)

    def _on_request_list(self, msg, reply: Reply, now: float) -> None:
        self.listings = [pl for pl in self.listings if pl.reply.addr != reply.addr]   # a restart
        self.listings.append(Listing(reply))
        self._burst(now)

    def _burst(self, now: float) -> None:
        pl = self.listings[0]
        end = min(pl.next_index + PARAM_BURST, len(PARAM_SPECS))
        for i in range(pl.next_index, end):
            pl.reply(self.value_message(i))
        pl.next_index = end
        if end >= len(PARAM_SPECS):
            self.listings.pop(0)
        self._last_burst_s = now

    def _on_request_read(self, msg, reply: Reply, now: float) -> None:
        index = msg.param_index
        if index < 0:
            name = param_name(msg.param_id)
            try:
                index = self.stack.params.index(name)
            except ParamError:
                self.transport.statustext(f"no parameter {name!r}", mavlink.MAV_SEVERITY_WARNING)
                return
        if not 0 <= index < len(PARAM_SPECS):
            self.transport.statustext(f"no parameter with index {index} (0..{len(PARAM_SPECS) - 1})",
                                      mavlink.MAV_SEVERITY_WARNING)
            return
        reply(self.value_message(index))

    def _on_set(self, msg, reply: Reply, now: float) -> None:
        name = param_name(msg.param_id)
        try:
            index = self.stack.params.index(name)
        except ParamError as exc:
            self.transport.statustext(str(exc), mavlink.MAV_SEVERITY_WARNING)
            return
        spec = PARAM_SPECS[index]
        value = msg.param_value
        if is_int_param_type(msg.param_type):        # declared integer: bytewise, as AUTOPILOT_VERSION says
            as_int = decode_param(value, msg.param_type)
            c_cast = math.isfinite(value) and value == int(value) and spec.minimum <= value <= spec.maximum
            if spec.minimum <= as_int <= spec.maximum or not c_cast:
                value = as_int
        try:
            self.stack.set_param(name, value)
        except (ParamError, Refused) as exc:
            self.transport.statustext(f"param refused: {exc}", mavlink.MAV_SEVERITY_WARNING)
        self.transport.broadcast(self.value_message(index), now=True)   # answered even when refused: the value in force
