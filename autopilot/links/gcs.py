"""The GCS link (DESIGN.md "Links"): MAVLink 2 over UDP to ground stations and API clients.

Two UDP endpoints after PX4 SITL: the ground-station link (bound 127.0.0.1:18570+i, talks to
127.0.0.1:14550) and the API link (bound 127.0.0.1:14580+i, talks to 127.0.0.1:14540+i). Each link
answers whoever last sent to it. System id 1+i, component MAV_COMP_ID_AUTOPILOT1.

Times on this link are sim time: time_boot_ms = sim time, and the streams run at sim-time rates,
so a flight at 50x real time looks to a script like one in real time.
"""
from __future__ import annotations

import math
import socket
import sys
import time
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

from spider_link.fastlink import STREAM_MESSAGES, FastLink

from ..commander import FlightStack, Refused, State, px4_custom_mode
from ..mission_item import (
    MAV_FRAME_LOCAL_NED, USER_1, USER_2, MissionItem, MissionItemError, validate_item,
)
from ..params import PARAM_SPECS, ParamError

HOME_LAT_DEG = 13.7299       # KMITL, Bangkok (the paper's lab): local origin of GLOBAL_POSITION_INT
HOME_LON_DEG = 100.7782
HOME_ALT_M = 0.0
EARTH_RADIUS_M = 6378137.0
MISSION_CAPACITY = 512
OUTBOX_MAX_BYTES = 1200      # one datagram stays below a 1500-byte MTU
OUTBOX_MAX_AGE_S = 0.002     # wall clock: a queued frame waits at most this long
ARM_MAGIC_FORCE = 21196
PX4_MAIN_AUTO = 4
PX4_SUB_TAKEOFF, PX4_SUB_LOITER, PX4_SUB_MISSION, PX4_SUB_LAND = 2, 3, 4, 6

# Default streams [message id -> interval us of sim time]; SET_MESSAGE_INTERVAL changes them.
DEFAULT_STREAMS_US = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1_000_000,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1_000_000,
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: 1_000_000,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1_000_000,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 5_000_000,
    mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: 1_000_000,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 20_000,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 20_000,
    mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 20_000,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 100_000,
}


@dataclass
class Link:
    name: str
    sock: socket.socket
    remote: tuple[str, int]
    heard_from: bool = False


@dataclass
class Upload:
    """An upload in progress: the old mission stays active until every item has arrived."""

    peer: tuple[int, int]
    link: Link
    count: int
    items: list = field(default_factory=list)
    last_request_wall: float = 0.0
    retries: int = 0
    use_int: bool = True


class GcsLink:
    def __init__(self, stack: FlightStack, instance: int, forward_world, gcs_port: int | None = None,
                 api_port: int | None = None, gcs_remote: int = 14550, api_remote: int | None = None,
                 host: str = "127.0.0.1", log=None):
        self.stack = stack
        self.sysid = 1 + instance
        self.forward_world = forward_world        # callable(command, params) -> None, raises ValueError
        self.log = log or (lambda m: print(f"spider-autopilot: {m}", file=sys.stderr, flush=True))
        self.mav = mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=mavlink.MAV_COMP_ID_AUTOPILOT1)
        self.mav.robust_parsing = True
        self.fast = FastLink(self.sysid, mavlink.MAV_COMP_ID_AUTOPILOT1, STREAM_MESSAGES)
        self.links = [
            self._open("gcs", host, gcs_port or 18570 + instance, gcs_remote),
            self._open("api", host, api_port or 14580 + instance, api_remote or 14540 + instance),
        ]
        self.streams_us = dict(DEFAULT_STREAMS_US)
        self.next_due_us: dict[int, int] = {}
        self._next_any_due_us = 0
        self.outbox = bytearray()
        self._last_flush = 0.0
        self.upload: Upload | None = None
        self.mission_id = 0
        self.last_ack: dict[tuple[int, int, int], int] = {}
        self.bad_frames = 0
        self.sim_running = False

    def _open(self, name: str, host: str, port: int, remote_port: int) -> Link:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((host, port))
        s.setblocking(False)
        return Link(name, s, (host, remote_port))

    def sockets(self) -> list[socket.socket]:
        return [lk.sock for lk in self.links]

    # ---- sending --------------------------------------------------------------------------------
    def _bytes(self, msg) -> bytes:
        """Frame bytes of a pymavlink message, or the bytes the fast codec already packed."""
        if isinstance(msg, bytes):
            return msg
        self.mav.seq = self.fast.seq
        data = msg.pack(self.mav)
        self.fast.seq = (self.fast.seq + 1) & 0xFF    # one sequence for both packers
        return data

    def _send(self, msg, link: Link | None = None) -> None:
        """Broadcast (link None): queued in order with the streams; a reply to one link goes at once,
        after whatever was queued before it, so every client sees messages in the order they were made."""
        data = self._bytes(msg)
        if link is None:
            self.outbox += data
            if len(self.outbox) >= OUTBOX_MAX_BYTES:
                self.flush()
            return
        self.flush()
        self._sendto(link, data)

    def _sendto(self, lk: Link, data: bytes) -> None:
        try:
            lk.sock.sendto(data, lk.remote)
        except OSError:
            pass        # nobody listening yet: a ground station may come later

    def flush(self) -> None:
        """Send the queued broadcast frames, one datagram per link (MAVLink allows several frames a datagram)."""
        if self.outbox:
            data = bytes(self.outbox)
            self.outbox.clear()
            for lk in self.links:
                self._sendto(lk, data)
        self._last_flush = time.monotonic()

    def statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        self._send(self.mav.statustext_encode(severity, text.encode()[:50]))

    @property
    def _t_ms(self) -> int:
        return self.stack.time_us // 1000

    def _message(self, msg_id: int):
        st = self.stack
        m = st.measurement
        t = self._t_ms
        mav = self.mav
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            armed = st.state != State.DISARMED
            base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_AUTO_ENABLED | \
                (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
            if m is None:
                status = mavlink.MAV_STATE_BOOT
            elif st.state in (State.DISARMED, State.ARMED):
                status = mavlink.MAV_STATE_STANDBY
            else:
                status = mavlink.MAV_STATE_ACTIVE
            return mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base,
                                        px4_custom_mode(st.state), status)
        if m is None and msg_id not in (mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, mavlink.MAVLINK_MSG_ID_MISSION_CURRENT):
            return None
        if msg_id == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            sensors = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL |
                       mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION |
                       mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL |
                       mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)
            return mav.sys_status_encode(sensors, sensors, sensors, 0, 0, -1, -1, 0, 0, 0, 0, 0, 0)
        if msg_id == mavlink.MAVLINK_MSG_ID_SYSTEM_TIME:
            return mav.system_time_encode(0, t)
        pack = self.fast.pack           # the high-rate streams take the fast codec
        if msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            return pack(mavlink.MAVLink_attitude_message, t, m[6], m[7], m[8], m[9], m[10], m[11])
        if msg_id == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return pack(mavlink.MAVLink_local_position_ned_message, t, m[0], m[1], m[2], m[3], m[4], m[5])
        if msg_id == mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED:
            r = st.reference
            return pack(mavlink.MAVLink_position_target_local_ned_message, t, MAV_FRAME_LOCAL_NED,
                        0b0000_1001_1111_1000, r[0], r[1], -r[2], 0, 0, 0, 0, 0, 0, r[3], 0)
        if msg_id == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            lat, lon = local_to_global(m[0], m[1])
            return mav.global_position_int_encode(t, int(lat * 1e7), int(lon * 1e7), int((HOME_ALT_M - m[2]) * 1000),
                                                  int(-m[2] * 1000), int(m[3] * 100), int(m[4] * 100), int(m[5] * 100),
                                                  int((math.degrees(m[8]) % 360) * 100))
        if msg_id == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            return mav.home_position_encode(int(HOME_LAT_DEG * 1e7), int(HOME_LON_DEG * 1e7), int(HOME_ALT_M * 1000),
                                            0, 0, 0, [1, 0, 0, 0], 0, 0, 0)
        if msg_id == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, self._landed_state())
        if msg_id == mavlink.MAVLINK_MSG_ID_MISSION_CURRENT:
            return self._mission_current()
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT |
                    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT |
                    mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED)
            return mav.autopilot_version_encode(caps, (0 << 24) | (1 << 16), 0, 0, 0, bytes(8), bytes(8), bytes(8),
                                                0, 0, self.sysid)
        return None

    def _landed_state(self) -> int:
        st = self.stack
        if st.state in (State.DISARMED, State.ARMED):
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        if st.state == State.TAKEOFF:
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        if st.state == State.LAND:
            return mavlink.MAV_LANDED_STATE_LANDING
        return mavlink.MAV_LANDED_STATE_IN_AIR

    def _mission_current(self):
        st = self.stack
        ex = st.mission_executor
        total = len(st.mission)
        seq = ex.current_seq if ex else 0
        if not total:
            state = mavlink.MISSION_STATE_NO_MISSION
        elif ex is None:
            state = mavlink.MISSION_STATE_NOT_STARTED
        elif ex.finished:
            state = mavlink.MISSION_STATE_COMPLETE
        elif st.state == State.MISSION:
            state = mavlink.MISSION_STATE_ACTIVE
        else:
            state = mavlink.MISSION_STATE_PAUSED
        return self.mav.mission_current_encode(min(seq, max(total - 1, 0)), total, state,
                                               1 if st.state == State.MISSION else 0)

    def on_sim_step(self) -> None:
        """Called after each control step: the streams that are due at this sim time, and events."""
        self.sim_running = True
        t = self.stack.time_us
        if self.stack.events:
            for ev in self.stack.drain_events():
                self._on_event(ev)
        if t < self._next_any_due_us:
            self._maybe_flush()
            return
        batch = []
        for msg_id, interval in self.streams_us.items():
            if interval <= 0:
                continue
            due = self.next_due_us.get(msg_id, 0)
            if t >= due:
                msg = self._message(msg_id)
                if msg is not None:
                    batch.append(self._bytes(msg))
                self.next_due_us[msg_id] = t + interval if t - due >= interval else due + interval
        if batch:
            self._send(b"".join(batch))
        self._maybe_flush()

    def _maybe_flush(self) -> None:
        # In lockstep a frame takes ~0.1 ms of wall time: sending every frame's few streams on
        # their own would wake the client a thousand times more than needed. Real time (5 ms a
        # frame) still flushes every frame.
        if self.outbox and time.monotonic() - self._last_flush >= OUTBOX_MAX_AGE_S:
            self.flush()
        self._next_any_due_us = min((self.next_due_us.get(k, 0) for k, v in self.streams_us.items() if v > 0),
                                    default=1 << 62)

    def on_idle(self) -> None:
        """Without a running simulation, heartbeats still go out once a second (wall clock)."""
        self.flush()
        now = time.monotonic()
        if now - getattr(self, "_idle_hb", 0.0) >= 1.0:
            self._idle_hb = now
            self._send(self._message(mavlink.MAVLINK_MSG_ID_HEARTBEAT))

    def _on_event(self, ev) -> None:
        if ev.kind == "reached":
            self._send(self.mav.mission_item_reached_encode(ev.value))
        elif ev.kind == "mission_current":
            self._send(self._mission_current())
        elif ev.kind == "world":
            try:
                self.forward_world(ev.value.command, ev.value.params)
            except ValueError as exc:
                self.statustext(f"mission world command refused: {exc}", mavlink.MAV_SEVERITY_WARNING)
        elif ev.kind == "state":
            self._send(self._message(mavlink.MAVLINK_MSG_ID_HEARTBEAT))
        elif ev.kind == "armed":
            self.statustext("armed" if ev.value else "disarmed")

    # ---- receiving ------------------------------------------------------------------------------
    def poll(self) -> None:
        for lk in self.links:
            while True:
                try:
                    data, addr = lk.sock.recvfrom(65536)
                except (BlockingIOError, socket.timeout):
                    break
                except OSError:
                    break
                lk.remote = addr
                lk.heard_from = True
                try:
                    msgs = self.mav.parse_buffer(data) or []
                except Exception as exc:
                    self._bad(f"unparsable datagram from {addr}: {exc}")
                    continue
                for msg in msgs:
                    try:
                        self._dispatch(msg, lk)
                    except Exception as exc:     # one bad message must never take the vehicle down
                        self._bad(f"{msg.get_type()} from {addr} rejected: {exc!r}")
        self._upload_timeouts()

    def _bad(self, text: str) -> None:
        self.bad_frames += 1
        if self.bad_frames <= 10 or self.bad_frames % 1000 == 0:
            self.log(text)

    def _addressed_to_us(self, msg) -> bool:
        ts = getattr(msg, "target_system", 0)
        return ts in (0, self.sysid)

    def _dispatch(self, msg, lk: Link) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self._bad(f"bad MAVLink data on {lk.name} link: {getattr(msg, 'reason', '')}")
            return
        if not self._addressed_to_us(msg):
            return
        handler = getattr(self, f"_on_{kind.lower()}", None)
        if handler:
            handler(msg, lk)

    def _on_heartbeat(self, msg, lk):
        pass

    # ---- commands -------------------------------------------------------------------------------
    def _ack(self, msg, lk: Link, result: int, text: str | None = None) -> None:
        self._send(self.mav.command_ack_encode(msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()), lk)
        if text:
            self.statustext(text, mavlink.MAV_SEVERITY_WARNING if result != mavlink.MAV_RESULT_ACCEPTED
                            else mavlink.MAV_SEVERITY_INFO)

    def _on_command_long(self, msg, lk):
        self._command(msg, lk, (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7),
                      getattr(msg, "confirmation", 0))

    def _on_command_int(self, msg, lk):
        self._command(msg, lk, (msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z), 0)

    def _command(self, msg, lk, p, confirmation) -> None:
        key = (msg.get_srcSystem(), msg.get_srcComponent(), msg.command)
        if confirmation > 0 and key in self.last_ack:
            self._ack(msg, lk, self.last_ack[key])            # a retry: answer again, act once
            return
        text = None
        try:
            result = self._execute(msg.command, p, lk)
        except Refused as exc:
            result, text = mavlink.MAV_RESULT_DENIED, str(exc)
        except ValueError as exc:
            result, text = mavlink.MAV_RESULT_DENIED, f"command {msg.command} refused: {exc}"
        self.last_ack[key] = result
        self._ack(msg, lk, result, text)

    def _execute(self, command: int, p, lk) -> int:
        st = self.stack
        ok = mavlink.MAV_RESULT_ACCEPTED
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1:
                st.arm()
            elif p[0] == 0:
                st.disarm(force=int(p[1]) == ARM_MAGIC_FORCE)
            else:
                raise ValueError("param1 must be 0 (disarm) or 1 (arm)")
            return ok
        if command == mavlink.MAV_CMD_NAV_TAKEOFF:
            alt = p[6] if math.isfinite(p[6]) and p[6] > 0 else 1.0
            st.takeoff(alt)
            return ok
        if command == mavlink.MAV_CMD_NAV_LAND:
            st.land()
            return ok
        if command == mavlink.MAV_CMD_MISSION_START:
            first = int(p[0]) if math.isfinite(p[0]) else 0
            st.start_mission(first)
            return ok
        if command == mavlink.MAV_CMD_DO_SET_MODE:
            main, sub = int(p[1]), int(p[2])
            if main != PX4_MAIN_AUTO:
                return mavlink.MAV_RESULT_UNSUPPORTED
            if sub == PX4_SUB_MISSION:
                st.start_mission()
            elif sub == PX4_SUB_LOITER:
                st.hold()
            elif sub == PX4_SUB_LAND:
                st.land()
            elif sub == PX4_SUB_TAKEOFF:
                st.takeoff(1.0)
            else:
                return mavlink.MAV_RESULT_UNSUPPORTED
            return ok
        if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval = int(p[0]), p[1]
            if msg_id not in DEFAULT_STREAMS_US:
                return mavlink.MAV_RESULT_UNSUPPORTED
            self.streams_us[msg_id] = DEFAULT_STREAMS_US[msg_id] if interval == 0 else (-1 if interval < 0 else int(interval))
            self.next_due_us[msg_id] = 0
            self._next_any_due_us = 0
            return ok
        if command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            m = self._message(int(p[0]))
            if m is None:
                return mavlink.MAV_RESULT_UNSUPPORTED
            self._send(m, lk)
            return ok
        if command == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._send(self._message(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION), lk)
            return ok
        if command in (USER_1, USER_2):
            self.forward_world(command, tuple(p[:4]))
            return ok
        return mavlink.MAV_RESULT_UNSUPPORTED

    # ---- parameters -----------------------------------------------------------------------------
    def _param_value(self, index: int, lk) -> None:
        spec = PARAM_SPECS[index]
        value = float(self.stack.params.values[index])
        self._send(self.mav.param_value_encode(spec.name.encode(), value, spec.mav_type, len(PARAM_SPECS), index), lk)

    def _on_param_request_list(self, msg, lk):
        for i in range(len(PARAM_SPECS)):
            self._param_value(i, lk)

    def _on_param_request_read(self, msg, lk):
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id.decode().rstrip("\x00")
        index = msg.param_index
        if index < 0:
            try:
                index = self.stack.params.index(name)
            except ParamError:
                return
        if 0 <= index < len(PARAM_SPECS):
            self._param_value(index, lk)

    def _on_param_set(self, msg, lk):
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id.decode().rstrip("\x00")
        try:
            index = self.stack.params.index(name)
        except ParamError as exc:
            self.statustext(str(exc), mavlink.MAV_SEVERITY_WARNING)
            return
        try:
            self.stack.set_param(name, msg.param_value)
        except (ParamError, Refused) as exc:
            self.statustext(f"param refused: {exc}", mavlink.MAV_SEVERITY_WARNING)
        self._param_value(index, lk)      # answered even when refused: the value in force

    # ---- mission protocol -----------------------------------------------------------------------
    def _mission_ack(self, lk, peer, result: int, mission_type: int = 0) -> None:
        self._send(self.mav.mission_ack_encode(peer[0], peer[1], result, mission_type), lk)

    def _on_mission_count(self, msg, lk):
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.mission_type != mavlink.MAV_MISSION_TYPE_MISSION:
            self._mission_ack(lk, peer, mavlink.MAV_MISSION_UNSUPPORTED, msg.mission_type)
            return
        if msg.count > MISSION_CAPACITY:
            self._mission_ack(lk, peer, mavlink.MAV_MISSION_NO_SPACE)
            return
        if msg.count == 0:
            self._replace_mission([], lk, peer)
            return
        self.upload = Upload(peer, lk, msg.count)
        self._request_next()

    def _request_next(self) -> None:
        up = self.upload
        seq = len(up.items)
        req = self.mav.mission_request_int_encode(up.peer[0], up.peer[1], seq, 0) if up.use_int else \
            self.mav.mission_request_encode(up.peer[0], up.peer[1], seq, 0)
        self._send(req, up.link)
        up.last_request_wall = time.monotonic()

    def _upload_timeouts(self) -> None:
        up = self.upload
        if up is None or time.monotonic() - up.last_request_wall < 0.25:
            return
        if up.retries >= 5:
            self.log("mission upload timed out; the old mission is kept")
            self._mission_ack(up.link, up.peer, mavlink.MAV_MISSION_OPERATION_CANCELLED)
            self.upload = None
            return
        up.retries += 1
        self._request_next()

    def _on_mission_item_int(self, msg, lk):
        self._on_item(msg, lk, msg.x * 1e-4, msg.y * 1e-4, True)

    def _on_mission_item(self, msg, lk):
        self._on_item(msg, lk, msg.x, msg.y, False)

    def _on_item(self, msg, lk, x: float, y: float, is_int: bool) -> None:
        up = self.upload
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        if up is None or peer != up.peer:
            return
        if not is_int:
            up.use_int = False
        expected = len(up.items)
        if msg.seq != expected:
            self._request_next()                       # out of order or duplicate: ask again
            return
        item = MissionItem(msg.seq, msg.frame, msg.command, msg.current, msg.autocontinue, msg.param1, msg.param2,
                           msg.param3, msg.param4, float(x), float(y), float(msg.z))
        try:
            validate_item(item)
        except MissionItemError as exc:
            self.statustext(f"mission item {msg.seq} rejected: {exc}", mavlink.MAV_SEVERITY_WARNING)
            self._mission_ack(lk, peer, exc.mav_result)
            self.upload = None
            return
        up.items.append(item)
        up.retries = 0
        if len(up.items) < up.count:
            self._request_next()
        else:
            self.upload = None
            self._replace_mission(up.items, lk, peer)

    def _replace_mission(self, items, lk, peer) -> None:
        try:
            self.stack.set_mission(items)
        except Refused as exc:
            self.statustext(str(exc), mavlink.MAV_SEVERITY_WARNING)
            self._mission_ack(lk, peer, mavlink.MAV_MISSION_DENIED)
            return
        self.mission_id = (self.mission_id + 1) & 0xFFFFFFFF or 1
        self._mission_ack(lk, peer, mavlink.MAV_MISSION_ACCEPTED)
        self._send(self._mission_current())

    def _on_mission_clear_all(self, msg, lk):
        self._replace_mission([], lk, (msg.get_srcSystem(), msg.get_srcComponent()))

    def _on_mission_request_list(self, msg, lk):
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.mission_type != mavlink.MAV_MISSION_TYPE_MISSION:
            self._send(self.mav.mission_count_encode(peer[0], peer[1], 0, msg.mission_type), lk)
            return
        self._send(self.mav.mission_count_encode(peer[0], peer[1], len(self.stack.mission), 0), lk)

    def _send_item(self, msg, lk, as_int: bool) -> None:
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        if not 0 <= msg.seq < len(self.stack.mission):
            self._mission_ack(lk, peer, mavlink.MAV_MISSION_INVALID_SEQUENCE)
            return
        it = self.stack.mission[msg.seq]
        if as_int:
            out = self.mav.mission_item_int_encode(peer[0], peer[1], it.seq, it.frame, it.command, 0, it.autocontinue,
                                                   it.param1, it.param2, it.param3, it.param4,
                                                   _to_int(it.x), _to_int(it.y), it.z, 0)
        else:
            out = self.mav.mission_item_encode(peer[0], peer[1], it.seq, it.frame, it.command, 0, it.autocontinue,
                                               it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z, 0)
        self._send(out, lk)

    def _on_mission_request_int(self, msg, lk):
        self._send_item(msg, lk, True)

    def _on_mission_request(self, msg, lk):
        self._send_item(msg, lk, False)

    def _on_mission_ack(self, msg, lk):
        pass                                            # end of a download

    def _on_set_mode(self, msg, lk):
        pass

    def close(self) -> None:
        for lk in self.links:
            lk.sock.close()


def _to_int(v: float) -> int:
    """MISSION_ITEM_INT local frames carry x, y in metres * 1e4; NaN has no int: 0."""
    return 0 if not math.isfinite(v) else int(round(v * 1e4))


def local_to_global(north_m: float, east_m: float) -> tuple[float, float]:
    lat = HOME_LAT_DEG + math.degrees(north_m / EARTH_RADIUS_M)
    lon = HOME_LON_DEG + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))))
    return lat, lon
