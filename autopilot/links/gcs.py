"""The GCS link (DESIGN.md "Links"): MAVLink 2 over UDP to ground stations and API clients.

Two UDP endpoints after PX4 SITL: the ground-station link (bound 127.0.0.1:18570+i, talks to
127.0.0.1:14550) and the API link (bound 127.0.0.1:14580+i, talks to 127.0.0.1:14540+i). System id
1+i, component MAV_COMP_ID_AUTOPILOT1. Times on this link are sim time: time_boot_ms = sim time and
the streams run at sim-time rates, so a flight at 50x real time looks to a script like one in real
time. Protocol timeouts (mission upload) are wall-clock time, as the ground station's are.

What each protocol does here, with the section of mavlink.io's developer guide it follows:

Heartbeat and links ("Heartbeat/Connection Protocol": "HEARTBEAT Broadcast Frequency", "Connecting to a GCS"):
  HEARTBEAT at 1 Hz (sim time; 1 Hz wall clock before the simulation runs): MAV_TYPE_QUADROTOR,
  MAV_AUTOPILOT_PX4, PX4 custom modes (commander.py), system_status BOOT until sensor data arrive,
  STANDBY on the ground, ACTIVE in flight. A ground station is known by its traffic: every address
  that sends a valid MAVLink message on a link (ground stations send HEARTBEAT at 1 Hz) joins that
  link's peers and receives its streams and broadcasts until it has been silent for PEER_TIMEOUT_S;
  the link's default remote (14550 or 14540+i) always receives them. Garbage does not make a
  peer. Replies (COMMAND_ACK, PARAM_VALUE of a read, mission transfer messages) go to the address
  the request came from, so several ground stations on one link or on both links each get their own
  answers. Each link has its own sequence numbers and its own stream rates. STATUSTEXT (operator
  messages: refusals and their reasons, arming, mission events) is broadcast on every link.

Parameters ("Parameter Protocol"):
  The table of params.py. PARAM_REQUEST_LIST streams every PARAM_VALUE (param_count = table size,
  param_index = position) to the requester, PARAM_BURST at a time with pauses between bursts;
  PARAM_REQUEST_READ by index (param_index >= 0) or by name (param_index = -1); an unknown one gets a
  STATUSTEXT and no PARAM_VALUE ("Read Single Parameter"). PARAM_SET is always answered with a
  PARAM_VALUE broadcast on every link carrying the value in force: the old one when the set is
  refused (unknown values, NaN, inf, out of range, not an integer for an INT32 parameter), with the
  reason in STATUSTEXT ("Write Parameters"). Types: MAV_PARAM_TYPE_INT32 for the *_CTRL law choices,
  MAV_PARAM_TYPE_REAL32 for the rest. Integer encoding ("Parameter Encoding"): bytewise, and
  AUTOPILOT_VERSION says so with MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE. The vehicle presents
  itself as MAV_AUTOPILOT_PX4, and every PX4-aware client decodes INT32 parameters of a PX4 vehicle
  bytewise (MAVProxy's handle_px4_param_value, MAVSDK's MavlinkParameterClient, QGroundControl), so
  C-cast (the deprecated PARAM_FLOAT bit, ArduPilot's way) would show them garbage. On PARAM_SET the
  declared param_type says how the value is encoded; for an INT32 parameter the two encodings cannot
  be confused (0..2 bytewise are denormal floats, 1.0 and 2.0 as bits are above 1e9), so a C-cast
  sender is understood too. A set takes effect at the next control step, bumplessly
  (FlightStack.set_param says how).

Missions ("Mission Protocol"):
  Upload (MISSION_COUNT, then MISSION_REQUEST_INT per item, MISSION_ACK) is atomic: the items
  collect aside and replace the stored mission only when the last one has arrived and been validated
  ("Upload a Mission to the Vehicle": "A new mission should be fully uploaded and accepted before the
  old mission is replaced"). Requests are addressed to the uploader's system and component. An item
  out of order or a duplicate is dropped and the expected one re-requested. The legacy MISSION_ITEM
  is accepted in answer to a request, and from then on the upload asks with the legacy
  MISSION_REQUEST (MAVProxy with wp_use_mission_int 0 works this way; MAVSDK refuses MISSION_REQUEST,
  so the vehicle never starts with it). Timeouts and retries ("Timeouts and Retries": default
  1500 ms, mission items 250 ms, at most 5 retries): every item request is re-sent after 250 ms
  without the item, at most 5 times; the upload is then cancelled with MISSION_ACK
  MAV_MISSION_OPERATION_CANCELLED and the old mission kept. 250 ms x (1 + 5) = 1.5 s, the default
  timeout, from the last item heard to the cancel. A MISSION_ACK error from the uploader during an upload
  cancels it ("Canceling Operations"): back to idle, old mission kept. (An ACCEPTED MISSION_ACK
  ends a download and leaves an upload alone.) MISSION_ACK results
  ("Errors/Completion"): ACCEPTED; NO_SPACE for a count above MISSION_CAPACITY; UNSUPPORTED for an
  unsupported command or for the geofence and rally mission types (this vehicle has neither, and
  AUTOPILOT_VERSION does not claim MISSION_FENCE/MISSION_RALLY); UNSUPPORTED_FRAME; INVALID_PARAM1..7
  for a NaN or out-of-range param1..4, x, y, z (mission_item.validate_item); INVALID_SEQUENCE for an
  item seq beyond the announced count (and for a download request of a seq that does not exist);
  DENIED for an upload or clear while the mission runs, or an upload while another ground station's
  upload is in progress; OPERATION_CANCELLED for a timed-out upload; ERROR for an item that arrives
  when no upload is in progress (the last item of a finished upload is answered with its ACK again,
  in case that ACK was lost). Download: MISSION_REQUEST_LIST -> MISSION_COUNT, then MISSION_ITEM_INT
  per MISSION_REQUEST_INT and MISSION_ITEM per legacy MISSION_REQUEST (float x/y: a MAVProxy user's
  local-frame mission comes back unscaled); `current` marks the vehicle's current item. Clear:
  MISSION_CLEAR_ALL or a count of 0, answered ACCEPTED. Current item: MISSION_SET_CURRENT and
  MAV_CMD_DO_SET_MISSION_CURRENT, success broadcast as MISSION_CURRENT, failure as STATUSTEXT
  ("Set Current Mission Item"). Progress: MISSION_ITEM_REACHED and MISSION_CURRENT broadcast when
  they change ("Monitor Mission Progress"). Local-frame x/y in MISSION_ITEM_INT are metres x 1e4
  ("Frames & Positional Information"), MAV_FRAME_MISSION x/y unscaled.
  Plan ids ("Detecting Mission/Plan Changes"): pymavlink's common dialect here (2.4.50) has no
  MISSION_CURRENT.mission_id, MISSION_ACK.opaque_id nor MISSION_COUNT.opaque_id, so the vehicle
  appends them itself as MAVLink 2 extension bytes after the fields the dialect knows (extensions do
  not change the CRC extra): clients with a newer dialect (QGroundControl, MAVSDK, newer pymavlink)
  read them; older ones ignore them. The id changes with every accepted upload (CRC-32 of an upload
  counter and the items, never 0) and is 0 with no mission.

Commands ("Command Protocol"):
  COMMAND_LONG and COMMAND_INT, each answered with one COMMAND_ACK addressed to the sender. A
  re-send with a higher `confirmation` and the same parameters within CMD_RETRY_WINDOW_S of the
  first is answered with the first's result and not acted on again. Results (MAV_RESULT):
  ACCEPTED; TEMPORARILY_REJECTED when retrying later will work (arming before sensor data, or while
  the simulator has been silent for HIL_SILENT_S, or while not at rest on the ground); DENIED for an
  invalid parameter (out-of-range disturbance, takeoff altitude, item number, arm value); FAILED
  when the vehicle state must change first (takeoff or mission start while disarmed, no mission,
  disarm in flight without force); UNSUPPORTED for commands, modes and messages this vehicle does not
  have. IN_PROGRESS is not used: no command here runs on after its ACK in the protocol's sense
  (takeoff, land and missions are flight modes, reported by HEARTBEAT, EXTENDED_SYS_STATE and the
  mission messages, as PX4 does). Supported: COMPONENT_ARM_DISARM (force = 21196), NAV_TAKEOFF
  (param7 altitude, default 1 m), NAV_LAND, MISSION_START (param1 first item), DO_SET_MODE with
  PX4's custom modes (main AUTO 4; sub MISSION 4, LOITER 3, LAND 6, TAKEOFF 2, READY 1), what
  MAVSDK's start_mission sends (1, 4, 4)), DO_PAUSE_CONTINUE, DO_SET_MISSION_CURRENT,
  SET_MESSAGE_INTERVAL / GET_MESSAGE_INTERVAL (MESSAGE_INTERVAL answer; -1 = off, 0 = not
  available), REQUEST_MESSAGE (param7: 0/1 requester, 2 every link), REQUEST_AUTOPILOT_CAPABILITIES,
  GET_HOME_POSITION, and the vehicle's MAV_CMD_USER_1 / USER_2 (DESIGN.md). AUTOPILOT_VERSION
  claims exactly what is implemented: MISSION_FLOAT, MISSION_INT, COMMAND_INT,
  PARAM_ENCODE_BYTEWISE, MAVLINK2; flight_sw_version = the package version (major.minor.patch,
  type dev). REQUEST_DATA_STREAM (deprecated; MAVProxy and Mission Planner send it) sets the rate
  of a group of streams on the requester's link, as ArduPilot does.

SPIDER_GCS_DEBUG=1 in the environment logs every message received (but HEARTBEAT) to stderr.
"""
from __future__ import annotations

import math
import os
import socket
import struct
import sys
import time
import zlib
from collections import namedtuple
from dataclasses import dataclass, field

from fastcrc import crc16
from pymavlink.dialects.v20 import common as mavlink

from spider_link.fastlink import STREAM_MESSAGES, FastLink

from ..commander import FlightStack, Refused, State, px4_custom_mode
from ..mission_item import (
    MAV_FRAME_LOCAL_NED, MAV_FRAME_MISSION, USER_1, USER_2, MissionItem, MissionItemError, validate_item,
)
from ..params import PARAM_SPECS, ParamError

HOME_LAT_DEG = 13.7299       # KMITL, Bangkok (the paper's lab): local origin of GLOBAL_POSITION_INT
HOME_LON_DEG = 100.7782
HOME_ALT_M = 0.0
EARTH_RADIUS_M = 6378137.0
MISSION_CAPACITY = 512       # items; MISSION_COUNT above it is answered MAV_MISSION_NO_SPACE
OUTBOX_MAX_BYTES = 1200      # one datagram stays below a 1500-byte MTU
OUTBOX_MAX_AGE_S = 0.002     # wall clock: a queued frame waits at most this long
PEER_TIMEOUT_S = 5.0         # wall clock: a peer silent this long (5 heartbeats at 1 Hz) stops receiving streams
ITEM_TIMEOUT_S = 0.25        # mission protocol: re-request an item after this (wall clock)
ITEM_RETRIES = 5             # mission protocol: then cancel the upload
CMD_RETRY_WINDOW_S = 3.0     # command protocol: a re-send within this is the same command
HIL_SILENT_S = 2.0           # arming check: sensor frames must have arrived this recently (wall clock)
PARAM_BURST = 16             # PARAM_REQUEST_LIST: values per burst ...
PARAM_BURST_GAP_S = 0.005    # ... and the pause between bursts (wall clock)
ARM_MAGIC_FORCE = 21196
PX4_MAIN_AUTO = 4
PX4_SUB_READY, PX4_SUB_TAKEOFF, PX4_SUB_LOITER, PX4_SUB_MISSION, PX4_SUB_LAND = 1, 2, 3, 4, 6
DEFAULT_TAKEOFF_ALT_M = 1.0
MIN_STREAM_INTERVAL_US = 1000

_RESULT_OF_REFUSAL = {"temporarily_rejected": mavlink.MAV_RESULT_TEMPORARILY_REJECTED,
                      "denied": mavlink.MAV_RESULT_DENIED, "failed": mavlink.MAV_RESULT_FAILED}
_INT_PARAM_TYPES = {mavlink.MAV_PARAM_TYPE_UINT8: "<B", mavlink.MAV_PARAM_TYPE_INT8: "<b",
                    mavlink.MAV_PARAM_TYPE_UINT16: "<H", mavlink.MAV_PARAM_TYPE_INT16: "<h",
                    mavlink.MAV_PARAM_TYPE_UINT32: "<I", mavlink.MAV_PARAM_TYPE_INT32: "<i"}
_LOCAL_FRAMES = frozenset({mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_OFFSET_NED,
                           mavlink.MAV_FRAME_LOCAL_ENU, mavlink.MAV_FRAME_LOCAL_FRD, mavlink.MAV_FRAME_LOCAL_FLU})
_HEADER_V2 = struct.Struct("<BBBBBBBHB")

# Default streams [message id -> interval us of sim time]; SET_MESSAGE_INTERVAL changes them per link.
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
# REQUEST_DATA_STREAM groups (deprecated, but what MAVProxy and Mission Planner send), after ArduPilot's.
DATA_STREAM_GROUPS = {
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: (mavlink.MAVLINK_MSG_ID_SYS_STATUS, mavlink.MAVLINK_MSG_ID_MISSION_CURRENT,
                                              mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE),
    mavlink.MAV_DATA_STREAM_RAW_CONTROLLER: (mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED,),
    mavlink.MAV_DATA_STREAM_POSITION: (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                                       mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
    mavlink.MAV_DATA_STREAM_EXTRA1: (mavlink.MAVLINK_MSG_ID_ATTITUDE,),
    mavlink.MAV_DATA_STREAM_EXTRA3: (mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, mavlink.MAVLINK_MSG_ID_HOME_POSITION),
}
# Messages REQUEST_MESSAGE can ask for once (the streams and these).
ONE_SHOT_MESSAGES = frozenset(DEFAULT_STREAMS_US) | {mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION}

_DEBUG = bool(os.environ.get("SPIDER_GCS_DEBUG"))    # log every message received but HEARTBEAT
Fast = namedtuple("Fast", "cls values")      # a message the fast codec packs


def package_version() -> tuple[int, int, int]:
    try:
        from importlib.metadata import version
        parts = [int(p) for p in version("rolling-spider-sitl").split(".")[:3]]
    except Exception:      # not installed (run from a checkout)
        parts = [0, 1, 0]
    return tuple((parts + [0, 0, 0])[:3])


@dataclass
class Peer:
    """A ground station or API client, known by the address it sends from."""

    addr: tuple[str, int]
    last_heard: float                    # wall clock
    sysid: int = 0
    compid: int = 0
    mav_type: int | None = None          # from its HEARTBEAT
    last_heartbeat: float | None = None


class Link:
    """One UDP endpoint: its socket, its peers, its stream rates, outbox and sequence numbers."""

    def __init__(self, name: str, sock: socket.socket, default_remote: tuple[str, int]):
        self.name = name
        self.sock = sock
        self.default_remote = default_remote
        self.peers: dict[tuple[str, int], Peer] = {}
        self.streams_us = dict(DEFAULT_STREAMS_US)
        self.next_due_us: dict[int, int] = {}
        self.next_any_due_us = 0
        self.outbox = bytearray()
        self.seq = 0

    @property
    def remote(self) -> tuple[str, int]:
        """The most recent sender (or the default remote): where a script on this link is."""
        if not self.peers:
            return self.default_remote
        return max(self.peers.values(), key=lambda p: p.last_heard).addr

    def targets(self, now: float) -> list[tuple[str, int]]:
        out = [self.default_remote]
        for addr, peer in list(self.peers.items()):
            if now - peer.last_heard > PEER_TIMEOUT_S:
                del self.peers[addr]
            elif addr != self.default_remote:
                out.append(addr)
        return out


@dataclass
class Upload:
    """An upload in progress: the old mission stays active until every item has arrived."""

    peer: tuple[int, int]
    link: Link
    addr: tuple[str, int]
    count: int
    items: list = field(default_factory=list)
    last_request_wall: float = 0.0
    retries: int = 0
    use_int: bool = True


@dataclass
class CommandRecord:
    params: tuple
    confirmation: int
    result: int
    wall: float


@dataclass
class ParamListing:
    link: Link
    addr: tuple[str, int]
    next_index: int = 0


def _same_params(a: tuple, b: tuple) -> bool:
    return all((x == y) or (math.isnan(x) and math.isnan(y)) for x, y in zip(a, b))


class GcsLink:
    def __init__(self, stack: FlightStack, instance: int, forward_world, gcs_port: int | None = None,
                 api_port: int | None = None, gcs_remote: int = 14550, api_remote: int | None = None,
                 host: str = "127.0.0.1", log=None):
        self.stack = stack
        self.sysid = 1 + instance
        self.compid = mavlink.MAV_COMP_ID_AUTOPILOT1
        self.forward_world = forward_world        # callable(command, params) -> None, raises ValueError
        self.log = log or (lambda m: print(f"spider-autopilot: {m}", file=sys.stderr, flush=True))
        self.mav = mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        self.rx = mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        self.rx.robust_parsing = True
        self.fast = FastLink(self.sysid, self.compid, STREAM_MESSAGES)
        self.links = [
            self._open("gcs", host, gcs_port or 18570 + instance, gcs_remote),
            self._open("api", host, api_port or 14580 + instance, api_remote or 14540 + instance),
        ]
        self._next_any_due_us = 0
        self._last_flush = 0.0
        self.upload: Upload | None = None
        self.last_upload: tuple | None = None      # (peer, addr, count, result) of the last finished upload
        self.mission_id = 0
        self._uploads = 0
        self.commands: dict[tuple[int, int, int], CommandRecord] = {}
        self.param_listings: list[ParamListing] = []
        self._param_burst_wall = 0.0
        self.bad_frames = 0
        self.sim_running = False
        self.last_step_wall: float | None = None
        self._idle_hb = 0.0
        self._version = package_version()

    def _open(self, name: str, host: str, port: int, remote_port: int) -> Link:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((host, port))
        s.setblocking(False)
        return Link(name, s, (host, remote_port))

    def sockets(self) -> list[socket.socket]:
        return [lk.sock for lk in self.links]

    # ---- encoding -------------------------------------------------------------------------------
    def _encode(self, lk: Link, msg) -> bytes:
        """Frame bytes of a message with the link's sequence number (each link counts its own)."""
        if isinstance(msg, Fast):
            self.fast.seq = lk.seq
            data = self.fast.pack(msg.cls, *msg.values)
        elif isinstance(msg, tuple):                 # (pymavlink message, extension bytes)
            data = self._pack_extended(lk, *msg)
        else:
            self.mav.seq = lk.seq
            data = msg.pack(self.mav)
        lk.seq = (lk.seq + 1) & 0xFF
        return data

    def _pack_extended(self, lk: Link, msg, extension: bytes) -> bytes:
        """A MAVLink 2 frame of msg with extension field bytes appended after the fields the dialect knows.

        The payload is the dialect's full payload, then the extension bytes, trailing zeros trimmed (as
        MAVLink 2 does); the CRC extra covers only the base fields, so it is the dialect's."""
        self.mav.seq = lk.seq
        frame = msg.pack(self.mav)
        plen = frame[1]
        payload = bytes(frame[10:10 + plen]).ljust(msg.unpacker.size, b"\0") + extension
        n = len(payload)
        while n > 1 and payload[n - 1] == 0:
            n -= 1
        mid = msg.id
        head = _HEADER_V2.pack(0xFD, n, 0, 0, lk.seq, self.sysid, self.compid, mid & 0xFFFF, mid >> 16)
        body = head + payload[:n]
        return body + struct.pack("<H", crc16.mcrf4xx(body[1:] + bytes((msg.crc_extra,))))

    # ---- sending --------------------------------------------------------------------------------
    def _queue(self, lk: Link, msg) -> None:
        lk.outbox += self._encode(lk, msg)
        if len(lk.outbox) >= OUTBOX_MAX_BYTES:
            self._flush_link(lk, time.monotonic())

    def _broadcast(self, msg, now: bool = False) -> None:
        """To every link's peers, in order with the streams; now=True sends it at once."""
        for lk in self.links:
            self._queue(lk, msg)
        if now:
            self.flush()

    def _reply(self, lk: Link, addr, msg) -> None:
        """To the requester only, at once, after whatever was queued on its link before it."""
        self._flush_link(lk, time.monotonic())
        self._sendto(lk, addr, self._encode(lk, msg))

    def _sendto(self, lk: Link, addr, data: bytes) -> None:
        try:
            lk.sock.sendto(data, addr)
        except OSError:
            pass        # nobody listening yet: a ground station may come later

    def _flush_link(self, lk: Link, now: float) -> None:
        if lk.outbox:
            data = bytes(lk.outbox)
            lk.outbox.clear()
            for addr in lk.targets(now):
                self._sendto(lk, addr, data)

    def flush(self) -> None:
        """Send the queued frames, one datagram per peer and link (MAVLink allows several frames a datagram)."""
        now = time.monotonic()
        for lk in self.links:
            self._flush_link(lk, now)
        self._last_flush = now

    def statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        self._broadcast(self.mav.statustext_encode(severity, text.encode()[:50]), now=True)

    # ---- messages -------------------------------------------------------------------------------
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
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self._autopilot_version()
        if msg_id == mavlink.MAVLINK_MSG_ID_MISSION_CURRENT:
            return self._mission_current()
        if msg_id == mavlink.MAVLINK_MSG_ID_SYSTEM_TIME:
            return mav.system_time_encode(0, t)
        if msg_id == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            return mav.home_position_encode(int(HOME_LAT_DEG * 1e7), int(HOME_LON_DEG * 1e7), int(HOME_ALT_M * 1000),
                                            0, 0, 0, [1, 0, 0, 0], 0, 0, 0)
        if msg_id == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            return self._sys_status()
        if m is None:
            return None
        if msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            return Fast(mavlink.MAVLink_attitude_message, (t, m[6], m[7], m[8], m[9], m[10], m[11]))
        if msg_id == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return Fast(mavlink.MAVLink_local_position_ned_message, (t, m[0], m[1], m[2], m[3], m[4], m[5]))
        if msg_id == mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED:
            r = st.reference
            return Fast(mavlink.MAVLink_position_target_local_ned_message,
                        (t, MAV_FRAME_LOCAL_NED, 0b0000_1001_1111_1000, r[0], r[1], -r[2], 0, 0, 0, 0, 0, 0, r[3], 0))
        if msg_id == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            lat, lon = local_to_global(m[0], m[1])
            return mav.global_position_int_encode(t, int(lat * 1e7), int(lon * 1e7), int((HOME_ALT_M - m[2]) * 1000),
                                                  int(-m[2] * 1000), int(m[3] * 100), int(m[4] * 100), int(m[5] * 100),
                                                  int((math.degrees(m[8]) % 360) * 100))
        if msg_id == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, self._landed_state())
        return None

    def _autopilot_version(self):
        caps = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT |
                mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE |
                mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
        major, minor, patch = self._version
        sw = (major << 24) | (minor << 16) | (patch << 8) | mavlink.FIRMWARE_VERSION_TYPE_DEV
        return self.mav.autopilot_version_encode(caps, sw, 0, 0, 0, bytes(8), bytes(8), bytes(8), 0, 0, self.sysid)

    def _sys_status(self):
        st = self.stack
        sensors = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL |
                   mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE |
                   mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION |
                   mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL |
                   mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL |
                   mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mavlink.MAV_SYS_STATUS_PREARM_CHECK)
        health = sensors
        if st.measurement is None or self._hil_silent():
            health = 0
        elif st.state == State.DISARMED and self._arming_problem() is not None:
            health &= ~mavlink.MAV_SYS_STATUS_PREARM_CHECK
        return self.mav.sys_status_encode(sensors, sensors, health, 0, 0, -1, -1, 0, 0, 0, 0, 0, 0)

    def _landed_state(self) -> int:
        st = self.stack
        if st.state in (State.DISARMED, State.ARMED):
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        if st.state == State.TAKEOFF:
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        if st.state == State.LAND:
            return mavlink.MAV_LANDED_STATE_LANDING
        return mavlink.MAV_LANDED_STATE_IN_AIR

    def _current_seq(self) -> int:
        st = self.stack
        ex = st.mission_executor
        if ex is not None and ex.finished:
            return len(st.mission)                    # past the last item: seq == total
        if ex is not None and st.state == State.MISSION:
            return ex.current_seq
        return st.current_item

    def _mission_current(self):
        """MISSION_CURRENT with the plan ids appended as extension bytes (mission_id, fence_id 0, rally 0)."""
        st = self.stack
        ex = st.mission_executor
        total = len(st.mission)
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
        mode = 1 if st.state == State.MISSION else 2
        msg = self.mav.mission_current_encode(self._current_seq() if total else 0, total if total else 0xFFFF,
                                              state, mode)
        return (msg, struct.pack("<III", self.mission_id, 0, 0))

    # ---- the control-step hook ------------------------------------------------------------------
    def on_sim_step(self) -> None:
        """Called after each control step: the streams that are due at this sim time, and events."""
        self.sim_running = True
        self.last_step_wall = now = time.monotonic()
        t = self.stack.time_us
        if self.stack.events:
            for ev in self.stack.drain_events():
                self._on_event(ev)
        if t >= self._next_any_due_us:
            cache = {}
            for lk in self.links:
                if t < lk.next_any_due_us:
                    continue
                batch = bytearray()
                nxt = 1 << 62
                for msg_id, interval in lk.streams_us.items():
                    if interval <= 0:
                        continue
                    due = lk.next_due_us.get(msg_id, 0)
                    if t >= due:
                        if msg_id in cache:
                            msg = cache[msg_id]
                        else:
                            msg = cache[msg_id] = self._message(msg_id)
                        if msg is not None:
                            batch += self._encode(lk, msg)
                        due = t + interval if t - due >= interval else due + interval
                        lk.next_due_us[msg_id] = due
                    nxt = min(nxt, due)
                lk.next_any_due_us = nxt
                if batch:
                    lk.outbox += batch
                    if len(lk.outbox) >= OUTBOX_MAX_BYTES:
                        self._flush_link(lk, now)
            self._next_any_due_us = min(lk.next_any_due_us for lk in self.links)
        # In lockstep a frame takes ~0.1 ms of wall time: sending every frame's few streams on their own
        # would wake the client far more than needed. Real time (5 ms a frame) still flushes every frame.
        if now - self._last_flush >= OUTBOX_MAX_AGE_S:
            self.flush()
        self._service(now)

    def on_idle(self) -> None:
        """Without a running simulation, heartbeats still go out once a second (wall clock)."""
        now = time.monotonic()
        if now - self._idle_hb >= 1.0:
            self._idle_hb = now
            self._broadcast(self._message(mavlink.MAVLINK_MSG_ID_HEARTBEAT))
        self.flush()
        self._service(now)

    def _service(self, now: float) -> None:
        """Timers: the mission upload's item timeout and the paced parameter list."""
        if self.upload is not None and now - self.upload.last_request_wall >= ITEM_TIMEOUT_S:
            self._upload_timeout()
        if self.param_listings and now - self._param_burst_wall >= PARAM_BURST_GAP_S:
            self._param_burst(now)

    def _on_event(self, ev) -> None:
        if ev.kind == "reached":
            self._broadcast(self.mav.mission_item_reached_encode(ev.value))
            if ev.value == len(self.stack.mission) - 1:
                self.statustext("mission complete")
        elif ev.kind == "mission_current":
            self._broadcast(self._mission_current())
        elif ev.kind == "world":
            try:
                self.forward_world(ev.value.command, ev.value.params)
            except ValueError as exc:
                self.statustext(f"mission world command refused: {exc}", mavlink.MAV_SEVERITY_WARNING)
        elif ev.kind == "state":
            self._broadcast(self._message(mavlink.MAVLINK_MSG_ID_HEARTBEAT))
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
                for msg in self._parse_datagram(data, lk, addr):
                    try:
                        self._dispatch(msg, lk, addr)
                    except Exception as exc:     # one bad message must never take the vehicle down
                        self._bad(f"{msg.get_type()} from {addr} rejected: {exc!r}")
        self._service(time.monotonic())

    def _parse_datagram(self, data: bytes, lk: Link, addr) -> list:
        """The messages of one datagram. A UDP datagram holds whole frames, so the parser starts clean for
        each one and a frame cut short at its end is reported, not kept to swallow the next datagram."""
        rx = self.rx
        rx.buf = bytearray()
        rx.buf_index = 0
        rx.expected_length = mavlink.HEADER_LEN_V1 + 2
        try:
            msgs = rx.parse_buffer(data) or []
        except Exception as exc:
            self._bad(f"bad MAVLink data on {lk.name} link from {addr}: unparsable datagram: {exc}")
            return []
        if rx.buf_len() > 0:
            self._bad(f"bad MAVLink data on {lk.name} link from {addr}: frame cut short ({rx.buf_len()} bytes)")
        return msgs

    def _bad(self, text: str) -> None:
        self.bad_frames += 1
        if self.bad_frames <= 10 or self.bad_frames % 1000 == 0:
            self.log(text)

    def _addressed_to_us(self, msg) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.sysid) and tc in (0, self.compid)

    def _dispatch(self, msg, lk: Link, addr) -> None:
        kind = msg.get_type()
        if _DEBUG and kind != "HEARTBEAT":
            self.log(f"rx {lk.name} {addr}: {msg}")
        if kind == "BAD_DATA":
            self._bad(f"bad MAVLink data on {lk.name} link: {getattr(msg, 'reason', '')}")
            return
        if msg.get_srcSystem() == self.sysid and msg.get_srcComponent() == self.compid:
            return                                       # our own frames, echoed back by a router
        now = time.monotonic()
        peer = lk.peers.get(addr)
        if peer is None:
            peer = lk.peers[addr] = Peer(addr, now)
        peer.last_heard = now
        peer.sysid, peer.compid = msg.get_srcSystem(), msg.get_srcComponent()
        if kind == "HEARTBEAT":
            peer.mav_type = msg.type
            peer.last_heartbeat = now
            return
        if not self._addressed_to_us(msg):
            return
        handler = getattr(self, f"_on_{kind.lower()}", None)
        if handler:
            handler(msg, lk, addr)

    # ---- commands -------------------------------------------------------------------------------
    def _ack(self, msg, lk: Link, addr, result: int, text: str | None = None) -> None:
        """COMMAND_ACK to the sender; the reason, if any, goes out as STATUSTEXT first, so that a client
        acting on the ACK (raising on a refusal, say) already has it."""
        if text:
            self.statustext(text, mavlink.MAV_SEVERITY_WARNING if result != mavlink.MAV_RESULT_ACCEPTED
                            else mavlink.MAV_SEVERITY_INFO)
        self._reply(lk, addr, self.mav.command_ack_encode(msg.command, result, 0, 0, msg.get_srcSystem(),
                                                          msg.get_srcComponent()))

    def _on_command_long(self, msg, lk, addr):
        self._command(msg, lk, addr, (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                                      msg.param7), msg.confirmation)

    def _on_command_int(self, msg, lk, addr):
        self._command(msg, lk, addr, (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y),
                                      msg.z), 0)

    def _command(self, msg, lk, addr, p, confirmation: int) -> None:
        key = (msg.get_srcSystem(), msg.get_srcComponent(), msg.command)
        now = time.monotonic()
        rec = self.commands.get(key)
        if (confirmation > 0 and rec is not None and confirmation >= rec.confirmation
                and now - rec.wall < CMD_RETRY_WINDOW_S and _same_params(p, rec.params)):
            rec.confirmation = confirmation
            self._ack(msg, lk, addr, rec.result)         # a retry: answer again, act once
            return
        text = None
        try:
            result = self._execute(msg.command, p, lk, addr)
        except Refused as exc:
            result, text = _RESULT_OF_REFUSAL[exc.kind], str(exc)
        except ValueError as exc:
            result, text = mavlink.MAV_RESULT_DENIED, f"command {msg.command} refused: {exc}"
        if isinstance(result, tuple):                    # (result, reason)
            result, text = result
        self.commands[key] = CommandRecord(tuple(p), confirmation, result, now)
        self._ack(msg, lk, addr, result, text)

    def _hil_silent(self) -> bool:
        return self.last_step_wall is None or time.monotonic() - self.last_step_wall > HIL_SILENT_S

    def _arming_problem(self) -> str | None:
        """The link-level arming check (the commander checks sensor data and being on the ground)."""
        if self.stack.measurement is not None and self._hil_silent():
            return f"arming refused: no sensor frame from the simulator for {HIL_SILENT_S:g} s"
        return None

    def _execute(self, command: int, p, lk, addr):
        st = self.stack
        ok = mavlink.MAV_RESULT_ACCEPTED
        unsupported = mavlink.MAV_RESULT_UNSUPPORTED
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1:
                problem = self._arming_problem()
                if problem is not None and st.state == State.DISARMED:
                    raise Refused(problem, "temporarily_rejected")
                st.arm()
            elif p[0] == 0:
                st.disarm(force=int(p[1]) == ARM_MAGIC_FORCE)
            else:
                raise Refused(f"arm/disarm refused: param1 {p[0]!r} is neither 1 (arm) nor 0 (disarm)", "denied")
            return ok
        if command == mavlink.MAV_CMD_NAV_TAKEOFF:
            st.takeoff(p[6] if math.isfinite(p[6]) and p[6] > 0 else DEFAULT_TAKEOFF_ALT_M)
            return ok
        if command == mavlink.MAV_CMD_NAV_LAND:
            st.land()
            return ok
        if command == mavlink.MAV_CMD_MISSION_START:
            if not math.isfinite(p[0]) or p[0] != int(p[0]):
                raise Refused(f"mission start refused: first item {p[0]!r} is not an item number", "denied")
            st.start_mission(int(p[0]))
            return ok
        if command == mavlink.MAV_CMD_DO_SET_MODE:
            return self._set_mode(p)
        if command == mavlink.MAV_CMD_DO_PAUSE_CONTINUE:
            if p[0] == 0:
                st.hold()
            elif p[0] == 1:
                if st.state != State.MISSION:
                    st.start_mission()
            else:
                raise Refused(f"pause/continue refused: param1 {p[0]!r} is neither 0 nor 1", "denied")
            return ok
        if command == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT:
            if p[0] != -1:
                if not math.isfinite(p[0]) or p[0] != int(p[0]):
                    raise Refused(f"set current item refused: {p[0]!r} is not an item number", "denied")
                st.set_current_item(int(p[0]))
                self._broadcast(self._mission_current(), now=True)
            return ok
        if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_message_interval(lk, p)
        if command == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            self._reply(lk, addr, self._message_interval(lk, p[0]))
            return ok
        if command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(lk, addr, p)
        if command == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._reply(lk, addr, self._autopilot_version())
            return ok
        if command == mavlink.MAV_CMD_GET_HOME_POSITION:
            self._reply(lk, addr, self._message(mavlink.MAVLINK_MSG_ID_HOME_POSITION))
            return ok
        if command in (USER_1, USER_2):
            self.forward_world(command, tuple(p[:4]))
            return ok
        return unsupported

    def _set_mode(self, p):
        """DO_SET_MODE with PX4's custom modes: param1 base mode (custom mode flag), param2 main, param3 sub mode."""
        st = self.stack
        base, main, sub = p[0], p[1], p[2]
        if not all(math.isfinite(v) for v in (base, main, sub)):
            raise Refused("set mode refused: NaN mode numbers", "denied")
        if not int(base) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED or int(main) != PX4_MAIN_AUTO:
            return (mavlink.MAV_RESULT_UNSUPPORTED,
                    f"mode {int(base)}/{int(main)}/{int(sub)} unsupported: only PX4 AUTO (custom 4) sub modes")
        sub = int(sub)
        if sub == PX4_SUB_MISSION:
            if st.state != State.MISSION:
                st.start_mission()
        elif sub == PX4_SUB_LOITER:
            st.hold()
        elif sub == PX4_SUB_LAND:
            st.land()
        elif sub == PX4_SUB_TAKEOFF:
            if st.state in (State.DISARMED, State.ARMED):
                st.takeoff(DEFAULT_TAKEOFF_ALT_M)
        elif sub == PX4_SUB_READY:
            if st.state not in (State.DISARMED, State.ARMED):
                raise Refused("mode READY refused: only on the ground", "failed")
        else:
            return mavlink.MAV_RESULT_UNSUPPORTED, f"PX4 AUTO sub mode {sub} unsupported"
        return mavlink.MAV_RESULT_ACCEPTED

    def _set_message_interval(self, lk: Link, p):
        msg_id, interval = p[0], p[1]
        if not math.isfinite(msg_id) or not math.isfinite(interval) or interval < -1:
            raise Refused(f"message interval refused: message {msg_id!r}, interval {interval!r} us", "denied")
        msg_id = int(msg_id)
        if msg_id not in DEFAULT_STREAMS_US:
            return mavlink.MAV_RESULT_UNSUPPORTED, f"message {msg_id} cannot be streamed"
        if interval == 0:
            value = DEFAULT_STREAMS_US[msg_id]
        elif interval < 0:
            value = -1
        else:
            value = max(int(interval), MIN_STREAM_INTERVAL_US)
        targets = self.links if math.isfinite(p[6]) and int(p[6]) == 2 else [lk]
        for link in targets:
            link.streams_us[msg_id] = value
            link.next_due_us[msg_id] = 0
            link.next_any_due_us = 0
        self._next_any_due_us = 0
        return mavlink.MAV_RESULT_ACCEPTED

    def _on_request_data_stream(self, msg, lk, addr):
        """REQUEST_DATA_STREAM (deprecated; MAVProxy sends it at connect): the group's streams on this link at
        req_message_rate Hz of sim time, or off (start_stop 0 or rate 0). MAV_DATA_STREAM_ALL = every group."""
        if msg.req_stream_id == mavlink.MAV_DATA_STREAM_ALL:
            ids = [i for group in DATA_STREAM_GROUPS.values() for i in group]
        else:
            ids = list(DATA_STREAM_GROUPS.get(msg.req_stream_id, ()))
        on = msg.start_stop and msg.req_message_rate > 0
        for msg_id in ids:
            lk.streams_us[msg_id] = max(int(1e6 / msg.req_message_rate), MIN_STREAM_INTERVAL_US) if on else -1
            lk.next_due_us[msg_id] = 0
        lk.next_any_due_us = 0
        self._next_any_due_us = 0

    def _message_interval(self, lk: Link, msg_id: float):
        """MESSAGE_INTERVAL: the link's interval, -1 when off, 0 when the message is not available."""
        mid = int(msg_id) if math.isfinite(msg_id) else -1
        interval = lk.streams_us.get(mid, 0)
        return self.mav.message_interval_encode(max(mid, 0), -1 if interval < 0 else interval)

    def _request_message(self, lk: Link, addr, p):
        if not math.isfinite(p[0]):
            raise Refused("message request refused: NaN message id", "denied")
        msg_id = int(p[0])
        if msg_id == mavlink.MAVLINK_MSG_ID_MESSAGE_INTERVAL:
            m = self._message_interval(lk, p[1])
        elif msg_id in ONE_SHOT_MESSAGES:
            m = self._message(msg_id)
            if m is None:
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED, f"message {msg_id} not available before sensor data"
        else:
            return mavlink.MAV_RESULT_UNSUPPORTED
        if math.isfinite(p[6]) and int(p[6]) == 2:
            self._broadcast(m, now=True)
        else:
            self._reply(lk, addr, m)
        return mavlink.MAV_RESULT_ACCEPTED

    # ---- parameters -----------------------------------------------------------------------------
    def _param_value(self, index: int):
        spec = PARAM_SPECS[index]
        value = float(self.stack.params.values[index])
        if spec.is_int:
            value = struct.unpack("<f", struct.pack("<i", int(value)))[0]     # bytewise (see the module doc)
        return self.mav.param_value_encode(spec.name.encode(), value, spec.mav_type, len(PARAM_SPECS), index)

    @staticmethod
    def _param_name(raw) -> str:
        return (raw if isinstance(raw, str) else raw.decode(errors="replace")).rstrip("\x00")

    def _on_param_request_list(self, msg, lk, addr):
        self.param_listings = [pl for pl in self.param_listings if pl.addr != addr]   # a restart
        self.param_listings.append(ParamListing(lk, addr))
        self._param_burst(time.monotonic())

    def _param_burst(self, now: float) -> None:
        pl = self.param_listings[0]
        end = min(pl.next_index + PARAM_BURST, len(PARAM_SPECS))
        for i in range(pl.next_index, end):
            self._reply(pl.link, pl.addr, self._param_value(i))
        pl.next_index = end
        if end >= len(PARAM_SPECS):
            self.param_listings.pop(0)
        self._param_burst_wall = now

    def _on_param_request_read(self, msg, lk, addr):
        index = msg.param_index
        if index < 0:
            name = self._param_name(msg.param_id)
            try:
                index = self.stack.params.index(name)
            except ParamError:
                self.statustext(f"no parameter {name!r}", mavlink.MAV_SEVERITY_WARNING)
                return
        if not 0 <= index < len(PARAM_SPECS):
            self.statustext(f"no parameter with index {index} (0..{len(PARAM_SPECS) - 1})",
                            mavlink.MAV_SEVERITY_WARNING)
            return
        self._reply(lk, addr, self._param_value(index))

    def _on_param_set(self, msg, lk, addr):
        name = self._param_name(msg.param_id)
        try:
            index = self.stack.params.index(name)
        except ParamError as exc:
            self.statustext(str(exc), mavlink.MAV_SEVERITY_WARNING)
            return
        spec = PARAM_SPECS[index]
        value = msg.param_value
        fmt = _INT_PARAM_TYPES.get(msg.param_type)
        if fmt is not None:                             # declared integer: bytewise, as AUTOPILOT_VERSION says
            as_int = struct.unpack(fmt, struct.pack("<f", value)[:struct.calcsize(fmt)])[0]
            c_cast = math.isfinite(value) and value == int(value) and spec.minimum <= value <= spec.maximum
            if spec.minimum <= as_int <= spec.maximum or not c_cast:
                value = float(as_int)
        try:
            self.stack.set_param(name, value)
        except (ParamError, Refused) as exc:
            self.statustext(f"param refused: {exc}", mavlink.MAV_SEVERITY_WARNING)
        self._broadcast(self._param_value(index), now=True)   # answered even when refused: the value in force

    # ---- mission protocol -----------------------------------------------------------------------
    def _mission_ack(self, lk, addr, peer, result: int, mission_type: int = 0, opaque_id: int = 0) -> None:
        ack = self.mav.mission_ack_encode(peer[0], peer[1], result, mission_type)
        self._reply(lk, addr, (ack, struct.pack("<I", opaque_id)))

    def _on_mission_count(self, msg, lk, addr):
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        up = self.upload
        if up is not None and (up.peer != peer or up.addr != addr):
            self.statustext("mission upload refused: another upload is in progress", mavlink.MAV_SEVERITY_WARNING)
            self._mission_ack(lk, addr, peer, mavlink.MAV_MISSION_DENIED, msg.mission_type)
            return
        self.upload = None                               # a new count from the uploader restarts its upload
        if msg.mission_type != mavlink.MAV_MISSION_TYPE_MISSION:
            self.statustext(f"mission type {msg.mission_type} unsupported (no geofence, no rally points)",
                            mavlink.MAV_SEVERITY_WARNING)
            self._mission_ack(lk, addr, peer, mavlink.MAV_MISSION_UNSUPPORTED, msg.mission_type)
            return
        if msg.count > MISSION_CAPACITY:
            self.statustext(f"mission upload refused: {msg.count} items, capacity {MISSION_CAPACITY}",
                            mavlink.MAV_SEVERITY_WARNING)
            self._mission_ack(lk, addr, peer, mavlink.MAV_MISSION_NO_SPACE)
            return
        if self.stack.state == State.MISSION:
            self.statustext("mission upload refused while the mission is running", mavlink.MAV_SEVERITY_WARNING)
            self._mission_ack(lk, addr, peer, mavlink.MAV_MISSION_DENIED)
            return
        if msg.count == 0:
            self._replace_mission([], lk, addr, peer)
            return
        self.upload = Upload(peer, lk, addr, msg.count)
        self._request_next()

    def _request_next(self) -> None:
        up = self.upload
        seq = len(up.items)
        req = self.mav.mission_request_int_encode(up.peer[0], up.peer[1], seq, 0) if up.use_int else \
            self.mav.mission_request_encode(up.peer[0], up.peer[1], seq, 0)
        self._reply(up.link, up.addr, req)
        up.last_request_wall = time.monotonic()

    def _upload_timeout(self) -> None:
        up = self.upload
        if up.retries >= ITEM_RETRIES:
            self.upload = None
            self.log(f"mission upload timed out at item {len(up.items)}; the old mission is kept")
            self.statustext("mission upload timed out; old mission kept", mavlink.MAV_SEVERITY_WARNING)
            self._mission_ack(up.link, up.addr, up.peer, mavlink.MAV_MISSION_OPERATION_CANCELLED)
            self.last_upload = None
            return
        up.retries += 1
        self._request_next()

    def _on_mission_item_int(self, msg, lk, addr):
        scale = 1e-4 if msg.frame in _LOCAL_FRAMES else 1.0
        self._on_item(msg, lk, addr, msg.x * scale, msg.y * scale, True)

    def _on_mission_item(self, msg, lk, addr):
        self._on_item(msg, lk, addr, msg.x, msg.y, False)

    def _on_item(self, msg, lk, addr, x: float, y: float, is_int: bool) -> None:
        up = self.upload
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        if up is None or peer != up.peer or addr != up.addr:
            last = self.last_upload
            if last is not None and last[:2] == (peer, addr) and msg.seq == last[2] - 1:
                self._mission_ack(lk, addr, peer, last[3], opaque_id=self.mission_id)   # our ACK was lost
            elif up is None or peer != up.peer:
                self._mission_ack(lk, addr, peer, mavlink.MAV_MISSION_ERROR, getattr(msg, "mission_type", 0))
            return
        if getattr(msg, "mission_type", 0) != mavlink.MAV_MISSION_TYPE_MISSION:
            self.upload = None
            self._mission_ack(lk, addr, peer, mavlink.MAV_MISSION_UNSUPPORTED, msg.mission_type)
            return
        if not is_int:
            up.use_int = False
        if msg.seq >= up.count:
            self.upload = None
            self.statustext(f"mission item {msg.seq} beyond the announced count {up.count}",
                            mavlink.MAV_SEVERITY_WARNING)
            self._mission_ack(lk, addr, peer, mavlink.MAV_MISSION_INVALID_SEQUENCE)
            return
        expected = len(up.items)
        if msg.seq != expected:
            self._request_next()                       # out of order or duplicate: dropped, ask again
            return
        if msg.frame == MAV_FRAME_MISSION and is_int:
            x, y = float(msg.x), float(msg.y)
        item = MissionItem(msg.seq, msg.frame, msg.command, msg.current, msg.autocontinue, msg.param1, msg.param2,
                           msg.param3, msg.param4, float(x), float(y), float(msg.z))
        try:
            validate_item(item)
        except MissionItemError as exc:
            self.upload = None
            self.statustext(f"mission item {msg.seq} rejected: {exc}", mavlink.MAV_SEVERITY_WARNING)
            self._mission_ack(lk, addr, peer, exc.mav_result)
            return
        up.items.append(item)
        up.retries = 0
        if len(up.items) < up.count:
            self._request_next()
        else:
            self.upload = None
            self._replace_mission(up.items, lk, addr, peer)

    def _replace_mission(self, items, lk, addr, peer) -> None:
        try:
            self.stack.set_mission(items)
        except Refused as exc:
            self.statustext(str(exc), mavlink.MAV_SEVERITY_WARNING)
            self._mission_ack(lk, addr, peer, mavlink.MAV_MISSION_DENIED)
            self.last_upload = (peer, addr, len(items), mavlink.MAV_MISSION_DENIED)
            return
        self._uploads += 1
        if items:
            key = repr([(it.seq, it.frame, it.command, it.autocontinue, it.param1, it.param2, it.param3, it.param4,
                         it.x, it.y, it.z) for it in items])
            self.mission_id = zlib.crc32(f"{self._uploads}:{key}".encode()) or 1
        else:
            self.mission_id = 0
        self._mission_ack(lk, addr, peer, mavlink.MAV_MISSION_ACCEPTED, opaque_id=self.mission_id)
        self.last_upload = (peer, addr, len(items), mavlink.MAV_MISSION_ACCEPTED)
        self.statustext(f"mission of {len(items)} items accepted" if items else "mission cleared")
        self._broadcast(self._mission_current(), now=True)

    def _on_mission_clear_all(self, msg, lk, addr):
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.mission_type not in (mavlink.MAV_MISSION_TYPE_MISSION, mavlink.MAV_MISSION_TYPE_ALL):
            self._mission_ack(lk, addr, peer, mavlink.MAV_MISSION_UNSUPPORTED, msg.mission_type)
            return
        if self.stack.state == State.MISSION:
            self.statustext("mission clear refused while the mission is running", mavlink.MAV_SEVERITY_WARNING)
            self._mission_ack(lk, addr, peer, mavlink.MAV_MISSION_DENIED, msg.mission_type)
            return
        self._replace_mission([], lk, addr, peer)

    def _on_mission_request_list(self, msg, lk, addr):
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.mission_type != mavlink.MAV_MISSION_TYPE_MISSION:
            self._mission_ack(lk, addr, peer, mavlink.MAV_MISSION_UNSUPPORTED, msg.mission_type)
            return
        count = self.mav.mission_count_encode(peer[0], peer[1], len(self.stack.mission), 0)
        self._reply(lk, addr, (count, struct.pack("<I", self.mission_id)))

    def _send_item(self, msg, lk, addr, as_int: bool) -> None:
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        if getattr(msg, "mission_type", 0) != mavlink.MAV_MISSION_TYPE_MISSION:
            self._mission_ack(lk, addr, peer, mavlink.MAV_MISSION_UNSUPPORTED, msg.mission_type)
            return
        if not 0 <= msg.seq < len(self.stack.mission):
            self._mission_ack(lk, addr, peer, mavlink.MAV_MISSION_INVALID_SEQUENCE)
            return
        it = self.stack.mission[msg.seq]
        current = 1 if msg.seq == self._current_seq() else 0
        if as_int:
            scale = 1e4 if it.frame in _LOCAL_FRAMES else 1.0
            out = self.mav.mission_item_int_encode(peer[0], peer[1], it.seq, it.frame, it.command, current,
                                                   it.autocontinue, it.param1, it.param2, it.param3, it.param4,
                                                   _to_int(it.x, scale), _to_int(it.y, scale), it.z, 0)
        else:
            out = self.mav.mission_item_encode(peer[0], peer[1], it.seq, it.frame, it.command, current,
                                               it.autocontinue, it.param1, it.param2, it.param3, it.param4,
                                               it.x, it.y, it.z, 0)
        self._reply(lk, addr, out)

    def _on_mission_request_int(self, msg, lk, addr):
        self._send_item(msg, lk, addr, True)

    def _on_mission_request(self, msg, lk, addr):
        self._send_item(msg, lk, addr, False)

    def _on_mission_ack(self, msg, lk, addr):
        """The end of a download (ACCEPTED); during an upload, an error from the uploader cancels it."""
        up = self.upload
        if (up is not None and msg.type != mavlink.MAV_MISSION_ACCEPTED
                and (msg.get_srcSystem(), msg.get_srcComponent()) == up.peer and addr == up.addr):
            self.upload = None
            self.log(f"mission upload cancelled by the ground station at item {len(up.items)} "
                     f"({mission_result_name(msg.type)}); the old mission is kept")
            self.statustext("mission upload cancelled; old mission kept", mavlink.MAV_SEVERITY_WARNING)

    def _on_set_mode(self, msg, lk, addr):
        """The deprecated SET_MODE message (older QGroundControl): the same modes as DO_SET_MODE, no ACK."""
        p = (msg.base_mode, (msg.custom_mode >> 16) & 0xFF, (msg.custom_mode >> 24) & 0xFF)
        try:
            result = self._set_mode(p)
        except Refused as exc:
            result = (mavlink.MAV_RESULT_FAILED, str(exc))
        if isinstance(result, tuple):
            self.statustext(result[1], mavlink.MAV_SEVERITY_WARNING)

    def _on_mission_set_current(self, msg, lk, addr):
        try:
            self.stack.set_current_item(msg.seq)
        except Refused as exc:
            self.statustext(str(exc), mavlink.MAV_SEVERITY_WARNING)
            return
        self._broadcast(self._mission_current(), now=True)

    def close(self) -> None:
        for lk in self.links:
            lk.sock.close()


def mission_result_name(result: int) -> str:
    entry = mavlink.enums["MAV_MISSION_RESULT"].get(result)
    return entry.name if entry else str(result)


def _to_int(v: float, scale: float) -> int:
    """MISSION_ITEM_INT x, y: local frames in metres * 1e4, others unscaled; NaN has no int: 0."""
    return 0 if not math.isfinite(v) else int(round(v * scale))


def local_to_global(north_m: float, east_m: float) -> tuple[float, float]:
    lat = HOME_LAT_DEG + math.degrees(north_m / EARTH_RADIUS_M)
    lon = HOME_LON_DEG + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))))
    return lat, lon
