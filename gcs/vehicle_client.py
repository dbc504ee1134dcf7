"""A small MAVLink ground-station client (pymavlink) for scripts: commands, mission upload, streams.

Every wait is bounded; failures raise `LinkError` with what was asked and what happened.
"""
from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")       # before pymavlink: MAVLink 2 framing

import math  # noqa: E402
import select  # noqa: E402
import socket  # noqa: E402
import struct  # noqa: E402
import time  # noqa: E402

from pymavlink import mavutil  # noqa: E402

from autopilot.mission_item import MissionItem  # noqa: E402
from spider_link.contract import decode_param, encode_param, is_int_param_type  # noqa: E402
from spider_link.fastlink import STREAM_MESSAGES, FastLink, decode_in_order  # noqa: E402

mavlink = mavutil.mavlink
GCS_SYSID = 255
GCS_COMPID = mavlink.MAV_COMP_ID_MISSIONPLANNER
# In lockstep the vehicle streams at sim-time rates, ~100x real time on the ground: a script that
# stops reading for a moment (waiting on another tool, say) fills Linux's default 208 KiB UDP
# buffer in about 0.1 s, and every datagram after that, a one-off PARAM_VALUE or COMMAND_ACK
# included, is dropped. Ask for 4 MiB (the kernel caps it at net.core.rmem_max).
RECV_BUFFER_BYTES = 4 << 20


class LinkError(RuntimeError):
    pass


def param_value(msg) -> float:
    """The value of a PARAM_VALUE: integer types are encoded bytewise in the float field (the vehicle's
    AUTOPILOT_VERSION says MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE, as PX4's does)."""
    return decode_param(msg.param_value, msg.param_type)


def result_name(result: int) -> str:
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name if entry else str(result)


def mission_result_name(result: int) -> str:
    entry = mavlink.enums["MAV_MISSION_RESULT"].get(result)
    return entry.name if entry else str(result)


class VehicleClient:
    """One vehicle seen through a pymavlink connection string (default: the API port udpin)."""

    def __init__(self, url: str, timeout_s: float = 10.0, tlog: str | None = None):
        self.url = url
        self.conn = mavutil.mavlink_connection(url, source_system=GCS_SYSID, source_component=GCS_COMPID,
                                               dialect="common")
        port = getattr(self.conn, "port", None)
        if isinstance(port, socket.socket) and port.type == socket.SOCK_DGRAM:
            port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECV_BUFFER_BYTES)
        # MAVLink .tlog as MAVProxy and QGroundControl write it: each frame, received or sent,
        # preceded by its wall-clock time in microseconds (big-endian uint64).
        self.tlog = open(tlog, "wb") if tlog else None
        if self.tlog:
            self.conn.mav.set_send_callback(self._log_sent)
        self.fast = FastLink(GCS_SYSID, GCS_COMPID, STREAM_MESSAGES)
        self.pending: list = []
        self.handlers = []                   # callables(msg) fed by every received message
        self.texts: list[str] = []
        self.heartbeat = None
        self.param_types: dict[str, int] = {}     # MAV_PARAM_TYPE of every parameter seen
        self.current_item: int | None = None      # the vehicle's current mission item, from the last download
        hb = self.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1,
                           timeout_s, "a vehicle heartbeat")
        self.target = hb.get_srcSystem()

    def close(self) -> None:
        self.conn.close()
        if self.tlog:
            self.tlog.close()

    def _log_sent(self, msg, *args) -> None:
        self.tlog.write(struct.pack(">Q", int(time.time() * 1e6)) + msg.get_msgbuf())

    # ---- receiving ------------------------------------------------------------------------------
    def _dispatch(self, msg) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT" and msg.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1:
            self.heartbeat = msg
        elif kind == "STATUSTEXT":
            self.texts.append(msg.text)
        elif kind == "PARAM_VALUE":
            self.param_types[msg.param_id] = msg.param_type
        for h in self.handlers:
            h(msg)

    def pump(self, timeout_s: float = 0.05):
        """Receive one message (or None after timeout_s) and hand it to the handlers.

        The high-rate streams (LOCAL_POSITION_NED, POSITION_TARGET_LOCAL_NED, ATTITUDE) are decoded
        by the fast codec; everything else by pymavlink. A datagram may hold several frames.
        """
        if not self.pending:
            self._read(timeout_s)
        while self.pending:
            msg = self.pending.pop(0)
            if msg.get_type() == "BAD_DATA":
                continue
            self.conn.messages[msg.get_type()] = msg
            self._dispatch(msg)
            return msg
        return None

    def _read(self, timeout_s: float) -> None:
        port = getattr(self.conn, "port", None)
        if port is None:                       # not a UDP link: let mavutil do it all
            msg = self.conn.recv_match(blocking=True, timeout=timeout_s)
            if msg is not None:
                self.pending.append(msg)
            return
        if not select.select([port], [], [], timeout_s)[0]:
            return
        data = self.conn.recv()                # keeps mavutil's idea of the peer address
        if not data:
            return
        if self.tlog:
            self.tlog.write(struct.pack(">Q", int(time.time() * 1e6)) + data)
        msgs, _leftover = decode_in_order(self.fast, self.conn.mav, data)   # in the order sent
        self.pending.extend(msgs)

    def wait_for(self, predicate, timeout_s: float, what: str):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.pump(min(0.1, max(deadline - time.monotonic(), 0.001)))
            if msg is not None and predicate(msg):
                return msg
        raise LinkError(f"timed out after {timeout_s:g} s waiting for {what} on {self.url}")

    # ---- commands -------------------------------------------------------------------------------
    def command(self, command: int, *params: float, timeout_s: float = 2.0, retries: int = 3,
                accept=(mavlink.MAV_RESULT_ACCEPTED,)) -> int:
        """COMMAND_LONG with retries (increasing confirmation); returns the MAV_RESULT, raises if not in accept."""
        p = list(params) + [0.0] * (7 - len(params))
        for confirmation in range(retries + 1):
            self.conn.mav.command_long_send(self.target, mavlink.MAV_COMP_ID_AUTOPILOT1, command, confirmation, *p[:7])
            try:
                ack = self.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == command, timeout_s,
                                    f"COMMAND_ACK of command {command}")
            except LinkError:
                continue
            if ack.result not in accept:
                reason = f" ({self.texts[-1]})" if self.texts else ""
                raise LinkError(f"command {command} answered {result_name(ack.result)}{reason}")
            return ack.result
        raise LinkError(f"command {command}: no COMMAND_ACK after {retries + 1} tries")

    def arm(self, timeout_s: float = 10.0) -> None:
        """Arm, retrying while the vehicle is not ready yet (no sensor data) until timeout_s."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
                return
            except LinkError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)

    def set_message_interval(self, msg_id: int, interval_us: int) -> None:
        self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us)

    # ---- missions -------------------------------------------------------------------------------
    def upload_mission(self, items: list[MissionItem], timeout_s: float = 5.0, use_int: bool = True) -> None:
        """Mission upload protocol (MISSION_COUNT, answer each MISSION_REQUEST(_INT), MISSION_ACK)."""
        m = self.conn.mav
        m.mission_count_send(self.target, mavlink.MAV_COMP_ID_AUTOPILOT1, len(items), 0)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.pump(0.1)
            if msg is None:
                continue
            kind = msg.get_type()
            if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and msg.target_system == GCS_SYSID:
                if not 0 <= msg.seq < len(items):
                    raise LinkError(f"vehicle requested item {msg.seq} of a {len(items)}-item mission")
                it = items[msg.seq]
                if kind == "MISSION_REQUEST_INT" and use_int:
                    m.mission_item_int_send(self.target, mavlink.MAV_COMP_ID_AUTOPILOT1, it.seq, it.frame, it.command,
                                            it.current, it.autocontinue, it.param1, it.param2, it.param3, it.param4,
                                            _to_int(it.x), _to_int(it.y), it.z, 0)
                else:
                    m.mission_item_send(self.target, mavlink.MAV_COMP_ID_AUTOPILOT1, it.seq, it.frame, it.command,
                                        it.current, it.autocontinue, it.param1, it.param2, it.param3, it.param4,
                                        it.x, it.y, it.z, 0)
                deadline = time.monotonic() + timeout_s
            elif kind == "MISSION_ACK" and msg.target_system == GCS_SYSID:
                if msg.type != mavlink.MAV_MISSION_ACCEPTED:
                    reason = f" ({self.texts[-1]})" if self.texts else ""
                    raise LinkError(f"mission upload refused: {mission_result_name(msg.type)}{reason}")
                return
        raise LinkError(f"mission upload timed out after {timeout_s:g} s without a request or ack")

    def download_mission(self, timeout_s: float = 5.0) -> list[MissionItem]:
        """The vehicle's mission, as uploaded. The vehicle marks its current item with `current` = 1 (Mission
        Protocol, download); that is vehicle state, not part of the mission: it is kept in
        self.current_item and the items come back with current = 0, like items loaded from a file."""
        m = self.conn.mav
        m.mission_request_list_send(self.target, mavlink.MAV_COMP_ID_AUTOPILOT1, 0)
        count = self.wait_for(lambda x: x.get_type() == "MISSION_COUNT", timeout_s, "MISSION_COUNT").count
        items = []
        self.current_item = None
        for seq in range(count):
            for _ in range(5):
                m.mission_request_int_send(self.target, mavlink.MAV_COMP_ID_AUTOPILOT1, seq, 0)
                try:
                    it = self.wait_for(lambda x: x.get_type() == "MISSION_ITEM_INT" and x.seq == seq, 1.0,
                                       f"MISSION_ITEM_INT {seq}")
                    break
                except LinkError:
                    continue
            else:
                raise LinkError(f"mission download: no item {seq}")
            if it.current:
                self.current_item = it.seq
            items.append(MissionItem(it.seq, it.frame, it.command, 0, it.autocontinue, it.param1, it.param2,
                                     it.param3, it.param4, it.x * 1e-4, it.y * 1e-4, it.z))
        m.mission_ack_send(self.target, mavlink.MAV_COMP_ID_AUTOPILOT1, mavlink.MAV_MISSION_ACCEPTED, 0)
        return items

    # ---- parameters -----------------------------------------------------------------------------
    def param_get(self, name: str, timeout_s: float = 2.0) -> float:
        for _ in range(3):
            self.conn.mav.param_request_read_send(self.target, mavlink.MAV_COMP_ID_AUTOPILOT1, name.encode(), -1)
            try:
                return param_value(self.wait_for(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name,
                                                 timeout_s, f"PARAM_VALUE {name}"))
            except LinkError:
                continue
        raise LinkError(f"no PARAM_VALUE for {name}")

    def param_set(self, name: str, value: float, timeout_s: float = 2.0) -> float:
        """PARAM_SET; returns the value in force (raises if the vehicle kept another value).

        A parameter whose type is known to be an integer (from an earlier PARAM_VALUE) is sent bytewise with
        its type, as ground stations do; otherwise as REAL32 (the vehicle takes that for integers too)."""
        ptype, wire = mavlink.MAV_PARAM_TYPE_REAL32, value
        known = self.param_types.get(name)
        if is_int_param_type(known):
            try:
                ptype, wire = known, encode_param(value, known)
            except ValueError:                # not an integer of that type: sent as REAL32, the vehicle answers
                pass
        self.conn.mav.param_set_send(self.target, mavlink.MAV_COMP_ID_AUTOPILOT1, name.encode(), wire, ptype)
        got = param_value(self.wait_for(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, timeout_s,
                                        f"PARAM_VALUE {name}"))
        if not math.isclose(got, value, rel_tol=1e-6, abs_tol=1e-9):
            reason = f" ({self.texts[-1]})" if self.texts else ""
            raise LinkError(f"{name}: vehicle kept {got:g}{reason}")
        return got

    def param_list(self, timeout_s: float = 5.0) -> dict[str, float]:
        self.conn.mav.param_request_list_send(self.target, mavlink.MAV_COMP_ID_AUTOPILOT1)
        values: dict[str, float] = {}
        total = None
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and (total is None or len(values) < total):
            msg = self.pump(0.1)
            if msg is not None and msg.get_type() == "PARAM_VALUE":
                values[msg.param_id] = param_value(msg)
                total = msg.param_count
        if total is None or len(values) < total:
            raise LinkError(f"parameter list incomplete: {len(values)} of {total}")
        return values


def _to_int(v: float) -> int:
    return 0 if not math.isfinite(v) else int(round(v * 1e4))
