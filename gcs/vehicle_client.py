"""A small MAVLink ground-station client (pymavlink) for scripts: commands, missions, parameters, streams.

Every wait is bounded; failures raise `LinkError` with what was asked and what happened. Every
exchange survives a lossy link: requests are re-sent until answered (see the timing constants
below), and a lost final answer is recovered as the protocol allows (a lost MISSION_ACK by
downloading the mission and comparing it with what was sent).
"""
from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")       # before pymavlink: MAVLink 2 framing

import math  # noqa: E402
import select  # noqa: E402
import socket  # noqa: E402
import struct  # noqa: E402
import time  # noqa: E402
from typing import Callable  # noqa: E402

import numpy as np  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from autopilot.mission_item import MissionItem  # noqa: E402
from spider_link.contract import decode_param, encode_param, is_int_param_type  # noqa: E402
from spider_link.fastlink import STREAM_MESSAGES, FastLink, decode_in_order  # noqa: E402

mavlink = mavutil.mavlink
GCS_SYSID = 255
GCS_COMPID = mavlink.MAV_COMP_ID_MISSIONPLANNER
AP = mavlink.MAV_COMP_ID_AUTOPILOT1
# In lockstep the vehicle streams at sim-time rates, ~100x real time on the ground: a script that
# stops reading for a moment (waiting on another tool, say) fills Linux's default 208 KiB UDP
# buffer in about 0.1 s, and every datagram after that, a one-off PARAM_VALUE or COMMAND_ACK
# included, is dropped. Ask for 4 MiB (the kernel caps it at net.core.rmem_max).
RECV_BUFFER_BYTES = 4 << 20

# ---- ground-side protocol timing: every wall-clock wait of this client, in one place -------------
# Two kinds of number. A re-send interval is short: a lost datagram then costs little, and a
# duplicate costs nothing (the vehicle answers it again without acting twice: the command retry
# cache, the mission protocol's re-request of the item it expects; PARAM_SET and the requests are
# idempotent). A give-up timeout is generous: in lockstep the vehicle streams at sim-time rates,
# and a client sharing the cores with eight stacks can be starved for seconds while its socket
# fills (issue 10: 11 of 24 flights failed on the 2-5 s timeouts this client had). Giving up on a
# vehicle that works is the worse failure: it leaves it mid-mission. Times of the flight itself
# (disturbances, indexes) are sim time, from the vehicle's time_boot_ms (gcs/fly.py).
CONNECT_TIMEOUT_S = 30.0         # VehicleClient(): the vehicle's first HEARTBEAT (callers may ask for less)
HEARTBEAT_PERIOD_S = 1.0         # this ground station's own HEARTBEAT, when asked for (as QGC and MAVSDK)
COMMAND_RESEND_S = 0.2           # COMMAND_LONG re-sent with confirmation + 1 while no COMMAND_ACK ...
COMMAND_RESEND_WINDOW_S = 2.0    # ... only this long after the first send: the vehicle knows a retry for
#                                  3 s (autopilot CMD_RETRY_WINDOW_S); a re-send after that would act again
COMMAND_TIMEOUT_S = 20.0         # no COMMAND_ACK this long after the first send: the command failed
ARM_TIMEOUT_S = 30.0             # arming re-tried this long while TEMPORARILY_REJECTED (no sensor data yet)
# A mission item (or download request) is re-sent when no new request (answer) has come within
# 3 round trips, as TCP's retransmission timeout: the round trip of every exchange answered at the
# first try is averaged (Karn's rule, weight 1/8), starting at MISSION_RTT_INITIAL_S, and the interval
# is kept within MIN..MAX. On loopback the round trip is 2-15 ms: a lost datagram costs ~30 ms; a
# starved client's longer round trips stretch the interval instead of flooding the vehicle. MAX
# keeps the uploader heard: the vehicle cancels an upload after 3 s without a word from it
# (autopilot UPLOAD_SILENCE_S): at 50 % loss a 1 s cap let that happen, and restarted uploads took 45-105 s.
MISSION_RTT_INITIAL_S = 0.03
MISSION_RESEND_MIN_S = 0.02
MISSION_RESEND_MAX_S = 0.25
MISSION_FINAL_ACK_WAIT_S = 1.0   # the last item re-sent this long for its MISSION_ACK; then download to confirm
MISSION_TIMEOUT_S = 20.0         # an upload or download that makes no progress this long has failed
PARAM_RESEND_S = 0.25            # PARAM_REQUEST_READ / PARAM_SET re-sent while no PARAM_VALUE
PARAM_TIMEOUT_S = 20.0           # no PARAM_VALUE (no progress of a list) this long: failed
WATCH_PERIOD_S = 0.2             # how often a `watch` callback runs while this client waits
DRAIN_MAX_DATAGRAMS = 32         # before a request, what is already waiting is read: this many datagrams at
DRAIN_MAX_S = 0.005              # most, for this long at most (a command is not delayed: ~1 ms at 70x lockstep)

LOCAL_FRAMES = frozenset({mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_OFFSET_NED,
                          mavlink.MAV_FRAME_LOCAL_ENU, mavlink.MAV_FRAME_LOCAL_FRD, mavlink.MAV_FRAME_LOCAL_FLU})
LOCAL_XY_SCALE = 1e4             # MISSION_ITEM_INT x, y of local frames: metres x 1e4 (other frames unscaled)
_REQUESTS = ("MISSION_REQUEST_INT", "MISSION_REQUEST")
# MISSION_ACK results that mean "the vehicle is not (or no longer) in this upload": start it again
_RESTART_RESULTS = frozenset({mavlink.MAV_MISSION_ERROR, mavlink.MAV_MISSION_OPERATION_CANCELLED})


def split_frames(data: bytes) -> list[bytes]:
    """The MAVLink frames of a datagram (a vehicle packs several in one), by their headers' lengths: v2 is
    10 header + payload + 2 CRC (+ 13 signature when signed), v1 is 6 + payload + 2. Bytes that start no frame
    are skipped up to the next start byte; a frame cut short at the end is kept as it is (a reader reports it)."""
    frames, i, n = [], 0, len(data)
    while i < n:
        magic = data[i]
        if magic == 0xFD and i + 3 <= n:
            size = 12 + data[i + 1] + (13 if data[i + 2] & 0x01 else 0)
        elif magic == 0xFE and i + 2 <= n:
            size = 8 + data[i + 1]
        else:
            nxt = [k for k in (data.find(b"\xfd", i + 1), data.find(b"\xfe", i + 1)) if k >= 0]
            i = min(nxt) if nxt else n
            continue
        frames.append(data[i:i + size])
        i += size
    return frames


class LinkError(RuntimeError):
    pass


class CommandRefused(LinkError):
    """The vehicle answered a command with a result the caller did not accept (`result`: MAV_RESULT)."""

    def __init__(self, message: str, result: int):
        super().__init__(message)
        self.result = result


class VehicleGone(LinkError):
    """The `watch` callback said the vehicle (its process) is gone: nothing more to try on this link."""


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


def signing_key_of(key: bytes | str) -> bytes:
    """The 32-byte MAVLink 2 signing key: given as is, or SHA-256 of a passphrase (as MAVProxy's `signing key`)."""
    if isinstance(key, (bytes, bytearray)):
        if len(key) != 32:
            raise ValueError(f"a signing key has 32 bytes, not {len(key)}")
        return bytes(key)
    from autopilot.mavlink.signing import key_of_passphrase
    try:
        return key_of_passphrase(key)
    except UnicodeEncodeError:
        raise ValueError("the signing passphrase must be ASCII (as MAVProxy's)") from None


def _allow_unsigned(mav, msg_id: int) -> bool:
    """With a key, the one unsigned message taken from the vehicle is its HEARTBEAT (never acted on): it
    tells a user whose vehicle has no key, or another one, what is wrong instead of a silent timeout."""
    return msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT


class VehicleClient:
    """One vehicle seen through a pymavlink connection string (default: the API port udpin).

    signing_key: bytes (the 32-byte key) or a passphrase: every message sent is signed, and of the
    vehicle's only signed ones are taken (and its unsigned HEARTBEAT). heartbeat_period_s: send this
    ground station's HEARTBEAT that often (None: never, as before; a `udpout:` link needs it to be
    heard first). watch: called every WATCH_PERIOD_S while waiting (e.g. a launcher's check_alive);
    whatever it raises ends the wait as VehicleGone.
    """

    def __init__(self, url: str, timeout_s: float = CONNECT_TIMEOUT_S, tlog: str | None = None,
                 signing_key: bytes | str | None = None, heartbeat_period_s: float | None = None,
                 watch: Callable[[], None] | None = None):
        self.url = url
        self.watch = watch
        self.heartbeat_period_s = heartbeat_period_s
        self._next_heartbeat_s = 0.0
        self._next_watch_s = 0.0
        key = signing_key_of(signing_key) if signing_key is not None else None
        self.conn = mavutil.mavlink_connection(url, source_system=GCS_SYSID, source_component=GCS_COMPID,
                                               dialect="common")
        self.signed = key is not None
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=_allow_unsigned)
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
        self.vehicle_signs: bool | None = None    # whether the vehicle's last HEARTBEAT was signed
        self._vehicle_key_ok = False               # ... with our key
        self.param_types: dict[str, int] = {}     # MAV_PARAM_TYPE of every parameter seen
        self.current_item: int | None = None      # the vehicle's current mission item, from the last download
        self.mission_rtt_s = MISSION_RTT_INITIAL_S   # smoothed round trip of the mission exchanges
        self.mission_id: int | None = None        # the vehicle's plan id (MISSION_CURRENT / MISSION_ACK extension)
        self.target = None
        try:
            hb = self.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == AP,
                               timeout_s, "a vehicle heartbeat")
        except BaseException:
            self.close()
            raise
        self.target = hb.get_srcSystem()

    def close(self) -> None:
        self.conn.close()
        if self.tlog:
            self.tlog.close()
            self.tlog = None

    def _log_sent(self, msg, *args) -> None:
        self.tlog.write(struct.pack(">Q", int(time.time() * 1e6)) + msg.get_msgbuf())

    # ---- receiving ------------------------------------------------------------------------------
    def _dispatch(self, msg) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT" and msg.get_srcComponent() == AP:
            self.heartbeat = msg
            header = getattr(msg, "_header", None)
            if header is not None:
                self.vehicle_signs = bool(header.incompat_flags & mavlink.MAVLINK_IFLAG_SIGNED)
                self._vehicle_key_ok = bool(getattr(msg, "_signed", False))
        elif kind == "STATUSTEXT":
            self.texts.append(msg.text)
        elif kind == "MISSION_CURRENT" and msg.get_srcComponent() == AP:
            plan = extension_u32(msg)
            if plan is not None:
                self.mission_id = plan
        elif kind == "PARAM_VALUE":
            self.param_types[msg.param_id] = msg.param_type
        for h in self.handlers:
            h(msg)

    def _housekeeping(self) -> None:
        """Our HEARTBEAT when due, and the watch."""
        now = time.monotonic()
        if self.heartbeat_period_s is not None and now >= self._next_heartbeat_s:
            self._next_heartbeat_s = now + self.heartbeat_period_s
            self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                         mavlink.MAV_STATE_ACTIVE)
        if self.watch is not None and now >= self._next_watch_s:
            self._next_watch_s = now + WATCH_PERIOD_S
            try:
                self.watch()
            except Exception as exc:
                raise VehicleGone(str(exc)) from exc

    def pump(self, timeout_s: float = 0.05):
        """Receive one message (or None after timeout_s) and hand it to the handlers.

        The high-rate streams (LOCAL_POSITION_NED, POSITION_TARGET_LOCAL_NED, ATTITUDE) are decoded
        by the fast codec; everything else by pymavlink. A datagram may hold several frames.
        """
        self._housekeeping()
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
            stamp = struct.pack(">Q", int(time.time() * 1e6))
            for frame in split_frames(data):       # one record a frame, as MAVProxy writes them
                self.tlog.write(stamp + frame)
        msgs, _leftover = decode_in_order(self.fast, self.conn.mav, data)   # in the order sent
        self.pending.extend(msgs)

    def drain(self, max_s: float = DRAIN_MAX_S, max_datagrams: int = DRAIN_MAX_DATAGRAMS) -> None:
        """Read (and dispatch) what is waiting already (the messages of at most max_datagrams datagrams, for at
        most max_s): a late or duplicated answer to an earlier request, which comes right behind the first,
        must not be taken for the answer to the next one."""
        end = time.monotonic() + max_s
        reads = 0
        while time.monotonic() < end:
            if not self.pending:
                if reads >= max_datagrams:
                    return
                reads += 1
            if self.pump(0.0) is None:
                return

    def wait_for(self, predicate, timeout_s: float, what: str):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.pump(min(0.1, max(deadline - time.monotonic(), 0.001)))
            if msg is not None and predicate(msg):
                return msg
        raise LinkError(f"timed out after {timeout_s:g} s waiting for {what} on {self.url}{self._signing_hint()}")

    def _from_vehicle(self, msg) -> bool:
        """Sent by the vehicle's autopilot (and, where the message is addressed, to us)."""
        if msg.get_srcSystem() != self.target or msg.get_srcComponent() != AP:
            return False
        target = getattr(msg, "target_system", None)
        return target is None or target in (0, GCS_SYSID)

    def _exchange(self, send: Callable[[], None], match, what: str, resend_s: float | None, timeout_s: float):
        """send(), re-sent every resend_s (None: the mission round-trip interval) until a message with
        match(msg) arrives (returned); LinkError after timeout_s without one."""
        start = time.monotonic()
        send()
        interval = resend_s if resend_s is not None else self._mission_resend_s()
        next_send = start + interval
        tries = 1
        while True:
            now = time.monotonic()
            if now - start >= timeout_s:
                raise LinkError(f"no {what} after {tries} requests in {timeout_s:g} s on {self.url}"
                                f"{self._signing_hint()}")
            if now >= next_send:
                send()
                tries += 1
                next_send = now + interval
            msg = self.pump(max(0.0, min(0.05, next_send - now)))
            if msg is not None and self._from_vehicle(msg) and match(msg):
                if resend_s is None and tries == 1:
                    self._mission_rtt(time.monotonic() - start)
                return msg

    def _mission_rtt(self, sample_s: float) -> None:
        self.mission_rtt_s += (sample_s - self.mission_rtt_s) / 8.0

    def _mission_resend_s(self) -> float:
        return min(MISSION_RESEND_MAX_S, max(MISSION_RESEND_MIN_S, 3.0 * self.mission_rtt_s))

    def _signing_hint(self) -> str:
        """Why the vehicle may not be answering, when signing says so."""
        if self.vehicle_signs is None:
            return ""
        if self.vehicle_signs and not self.signed:
            return " (the vehicle signs its messages: it refuses unsigned ones; give its signing key)"
        if self.signed and not self.vehicle_signs:
            return " (the vehicle's heartbeats are unsigned: it has no signing key)"
        if self.signed and not self._vehicle_key_ok:
            return " (the vehicle signs with another key)"
        return ""

    def _reason(self, first_text: int) -> str:
        """The vehicle's last STATUSTEXT since texts[first_text], as ' (text)'."""
        new = self.texts[first_text:]
        return f" ({new[-1]})" if new else ""

    # ---- commands -------------------------------------------------------------------------------
    def command(self, command: int, *params: float, timeout_s: float = COMMAND_TIMEOUT_S, retries: int | None = None,
                accept=(mavlink.MAV_RESULT_ACCEPTED,)) -> int:
        """COMMAND_LONG; returns the MAV_RESULT, raises CommandRefused if it is not in `accept`.

        Re-sent every COMMAND_RESEND_S with confirmation + 1 (command.md "Sequences") while no
        COMMAND_ACK has come, for COMMAND_RESEND_WINDOW_S at most (the vehicle then answers a re-send
        again but acts once), `retries` times at most (None: as often as fits); LinkError when no ACK
        has come after timeout_s."""
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        self.drain()
        first_text = len(self.texts)
        start = time.monotonic()
        confirmation = 0
        max_confirmation = min(255, 255 if retries is None else retries)
        self.conn.mav.command_long_send(self.target, AP, command, confirmation, *p[:7])
        next_send = start + COMMAND_RESEND_S
        while True:
            now = time.monotonic()
            if now - start >= timeout_s:
                raise LinkError(f"command {command}: no COMMAND_ACK after {confirmation + 1} tries in "
                                f"{timeout_s:g} s{self._signing_hint()}")
            if now >= next_send and confirmation < max_confirmation and now - start < COMMAND_RESEND_WINDOW_S:
                confirmation += 1
                self.conn.mav.command_long_send(self.target, AP, command, confirmation, *p[:7])
                next_send = now + COMMAND_RESEND_S
            msg = self.pump(max(0.0, min(0.05, next_send - now)))
            if msg is None or msg.get_type() != "COMMAND_ACK" or msg.command != command or not self._from_vehicle(msg):
                continue
            if msg.result not in accept:
                raise CommandRefused(f"command {command} answered {result_name(msg.result)}{self._reason(first_text)}",
                                     msg.result)
            return msg.result

    def arm(self, timeout_s: float = ARM_TIMEOUT_S) -> None:
        """Arm, retrying while the vehicle is not ready yet (TEMPORARILY_REJECTED: no sensor data) until timeout_s."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
                return
            except CommandRefused as exc:
                if exc.result != mavlink.MAV_RESULT_TEMPORARILY_REJECTED or time.monotonic() > deadline:
                    raise
            end = time.monotonic() + 0.1
            while time.monotonic() < end:
                self.pump(0.02)

    def set_message_interval(self, msg_id: int, interval_us: int) -> None:
        self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us)

    # ---- missions -------------------------------------------------------------------------------
    def _send_item(self, it: MissionItem, as_int: bool) -> None:
        m = self.conn.mav
        if as_int:
            scale = LOCAL_XY_SCALE if it.frame in LOCAL_FRAMES else 1.0
            m.mission_item_int_send(self.target, AP, it.seq, it.frame, it.command, it.current, it.autocontinue,
                                    it.param1, it.param2, it.param3, it.param4, _to_int(it.x, scale),
                                    _to_int(it.y, scale), it.z, 0)
        else:
            m.mission_item_send(self.target, AP, it.seq, it.frame, it.command, it.current, it.autocontinue,
                                it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z, 0)

    def upload_mission(self, items: list[MissionItem], timeout_s: float = MISSION_TIMEOUT_S,
                       use_int: bool = True) -> None:
        """Mission upload protocol (mission.md "Upload a Mission to the Vehicle"), made for lossy links.

        MISSION_COUNT is re-sent until the first item request comes; each request is answered with its
        item, and the last item sent is re-sent when no new request has come within the round-trip
        interval (the vehicle drops a duplicate and asks again). An ACCEPTED MISSION_ACK counts only
        after the last item went out (an earlier one is a late answer to an earlier upload); an ERROR or
        OPERATION_CANCELLED before then means the vehicle is not in this upload (the count was lost,
        or it gave up on us): it starts again. When no ACK comes within MISSION_FINAL_ACK_WAIT_S of the
        last item, the mission is downloaded and compared with what was sent ("Timeouts and Retries"):
        success only if the vehicle stores exactly this mission. Raises LinkError otherwise, after
        telling the vehicle the upload is cancelled."""
        n = len(items)
        m = self.conn.mav
        self.drain()
        first_text = len(self.texts)
        id_before = self.mission_id      # an ACCEPTED that carries it is the re-ACK of an earlier upload
        started = False                  # an item request of this upload has come
        last_sent: tuple[int, bool] | None = None      # (seq, as MISSION_ITEM_INT) of the last item sent
        final_sent_s: float | None = None              # when the last item first went out
        ignored: list[str] = []

        def send_count():
            m.mission_count_send(self.target, AP, n, 0)

        def send_last():
            self._send_item(items[last_sent[0]], last_sent[1])

        resend = send_count
        last_send_s = progress_s = time.monotonic()
        first_try_s: float | None = last_send_s        # the current message went out once, then: a round trip
        send_count()
        if n == 0:
            final_sent_s = last_send_s
        try:
            while True:
                now = time.monotonic()
                if now - progress_s >= timeout_s:
                    seen = f"; ignored {', '.join(ignored[-3:])}" if ignored else ""
                    raise LinkError(f"mission upload timed out after {timeout_s:g} s without a request or ack"
                                    f"{seen}{self._signing_hint()}")
                if final_sent_s is not None and now - final_sent_s >= MISSION_FINAL_ACK_WAIT_S:
                    self._confirm_by_download(items, use_int)
                    return
                interval = self._mission_resend_s()
                if now - last_send_s >= interval:
                    resend()
                    last_send_s, first_try_s = now, None
                msg = self.pump(max(0.0, min(0.01, last_send_s + interval - now)))
                if msg is None or not self._from_vehicle(msg):
                    continue
                kind = msg.get_type()
                if kind in _REQUESTS and msg.target_component in (0, GCS_COMPID):
                    if not 0 <= msg.seq < n or (not started and msg.seq != 0):
                        ignored.append(f"a request for item {msg.seq}")   # late, from an earlier upload
                        continue
                    now = time.monotonic()
                    if first_try_s is not None and (msg.seq == 0 if last_sent is None else msg.seq == last_sent[0] + 1):
                        self._mission_rtt(now - first_try_s)      # the answer to what went out once
                    started = True
                    progress_s = last_send_s = first_try_s = now
                    last_sent = (msg.seq, kind == "MISSION_REQUEST_INT" and use_int)
                    resend = send_last
                    send_last()
                    if msg.seq == n - 1 and final_sent_s is None:
                        final_sent_s = now
                elif kind == "MISSION_ACK" and msg.target_component in (0, GCS_COMPID) \
                        and getattr(msg, "mission_type", 0) == mavlink.MAV_MISSION_TYPE_MISSION:
                    if msg.type == mavlink.MAV_MISSION_ACCEPTED:
                        if final_sent_s is None:
                            ignored.append("an early MISSION_ACK ACCEPTED")
                            continue
                        plan = extension_u32(msg)
                        if n and plan is not None and id_before is not None and plan == id_before:
                            # every accepted upload changes the plan id ("Detecting Mission/Plan Changes"):
                            # this ACK is about the mission that was there before: look
                            self._confirm_by_download(items, use_int, after="an ACK of the old mission")
                            return
                        if plan is not None:
                            self.mission_id = plan
                        return
                    elif msg.type in _RESTART_RESULTS:
                        if final_sent_s is not None:          # maybe a late answer to a duplicate: look
                            self._confirm_by_download(items, use_int, after=mission_result_name(msg.type))
                            return
                        started, last_sent, resend = False, None, send_count   # not in this upload: again
                        send_count()
                        last_send_s, first_try_s = time.monotonic(), None
                    else:
                        raise LinkError(f"mission upload refused: {mission_result_name(msg.type)}"
                                        f"{self._reason(first_text)}")
        except LinkError:
            self._cancel_upload()
            raise

    def _cancel_upload(self) -> None:
        """MISSION_ACK OPERATION_CANCELLED ("Canceling Operations"): the vehicle stops waiting for items (it
        would otherwise re-request them for as long as it hears us). Best effort: sent twice, not confirmed."""
        try:
            for _ in range(2):
                self.conn.mav.mission_ack_send(self.target, AP, mavlink.MAV_MISSION_OPERATION_CANCELLED, 0)
        except OSError:
            pass

    def _confirm_by_download(self, items: list[MissionItem], use_int: bool, after: str = "no MISSION_ACK") -> None:
        """After the last item went out without its ACK: the upload succeeded if the vehicle stores exactly
        `items` now (as they travelled: x, y in 1e-4 m steps, floats as float32); LinkError otherwise."""
        try:
            stored = self.download_mission()
        except LinkError as exc:
            raise LinkError(f"mission upload: {after} after the last item, and the download to confirm failed: "
                            f"{exc}") from None
        diff = mission_difference(stored, [as_sent(it, use_int) for it in items])
        if diff:
            raise LinkError(f"mission upload failed: {after} after the last item, and the vehicle's mission is "
                            f"not the one sent ({diff})")

    def download_mission(self, timeout_s: float = MISSION_TIMEOUT_S) -> list[MissionItem]:
        """The vehicle's mission, as uploaded. The vehicle marks its current item with `current` = 1 (Mission
        Protocol, download); that is vehicle state, not part of the mission: it is kept in
        self.current_item and the items come back with current = 0, like items loaded from a file.
        Every request is re-sent at the round-trip interval until answered (download is stateless on the
        vehicle); LinkError when one stays unanswered for timeout_s."""
        m = self.conn.mav
        self.drain()
        count = self._exchange(lambda: m.mission_request_list_send(self.target, AP, 0),
                               lambda x: x.get_type() == "MISSION_COUNT", "MISSION_COUNT", None, timeout_s).count
        items = []
        self.current_item = None
        for seq in range(count):
            it = self._exchange(lambda: m.mission_request_int_send(self.target, AP, seq, 0),
                                lambda x: x.get_type() == "MISSION_ITEM_INT" and x.seq == seq,
                                f"MISSION_ITEM_INT {seq} (mission download)", None, timeout_s)
            if it.current:
                self.current_item = it.seq
            scale = 1.0 / LOCAL_XY_SCALE if it.frame in LOCAL_FRAMES else 1.0
            items.append(MissionItem(it.seq, it.frame, it.command, 0, it.autocontinue, it.param1, it.param2,
                                     it.param3, it.param4, it.x * scale, it.y * scale, it.z))
        m.mission_ack_send(self.target, AP, mavlink.MAV_MISSION_ACCEPTED, 0)
        return items

    # ---- parameters -----------------------------------------------------------------------------
    def param_get(self, name: str, timeout_s: float = PARAM_TIMEOUT_S) -> float:
        msg = self._exchange(
            lambda: self.conn.mav.param_request_read_send(self.target, AP, name.encode(), -1),
            lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, f"PARAM_VALUE {name}",
            PARAM_RESEND_S, timeout_s)
        return param_value(msg)

    def param_set(self, name: str, value: float, timeout_s: float = PARAM_TIMEOUT_S) -> float:
        """PARAM_SET; returns the value in force (raises if the vehicle kept another value).

        A parameter whose type is known to be an integer (from an earlier PARAM_VALUE) is sent bytewise with
        its type, as ground stations do; otherwise as REAL32 (the vehicle takes that for integers too).
        Re-sent every PARAM_RESEND_S until a PARAM_VALUE of it comes (setting twice is setting once)."""
        ptype, wire = mavlink.MAV_PARAM_TYPE_REAL32, value
        known = self.param_types.get(name)
        if is_int_param_type(known):
            try:
                ptype, wire = known, encode_param(value, known)
            except ValueError:                # not an integer of that type: sent as REAL32, the vehicle answers
                pass
        self.drain()
        first_text = len(self.texts)
        msg = self._exchange(
            lambda: self.conn.mav.param_set_send(self.target, AP, name.encode(), wire, ptype),
            lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, f"PARAM_VALUE {name}",
            PARAM_RESEND_S, timeout_s)
        got = param_value(msg)
        if not math.isclose(got, value, rel_tol=1e-6, abs_tol=1e-9):
            raise LinkError(f"{name}: vehicle kept {got:g}{self._reason(first_text)}")
        return got

    def param_list(self, timeout_s: float = PARAM_TIMEOUT_S) -> dict[str, float]:
        """Every parameter: PARAM_REQUEST_LIST, then the ones a lossy link dropped asked for by index."""
        m = self.conn.mav
        self.drain()
        by_index: dict[int, tuple[str, float]] = {}
        total = None
        start = last_progress = time.monotonic()
        m.param_request_list_send(self.target, AP)
        next_ask = start + PARAM_RESEND_S
        while total is None or len(by_index) < total:
            now = time.monotonic()
            if now - last_progress >= timeout_s:
                raise LinkError(f"parameter list incomplete: {len(by_index)} of {total}{self._signing_hint()}")
            if now >= next_ask:
                next_ask = now + PARAM_RESEND_S
                if total is None:
                    m.param_request_list_send(self.target, AP)
                else:
                    for i in [k for k in range(total) if k not in by_index][:20]:
                        m.param_request_read_send(self.target, AP, b"", i)
            msg = self.pump(0.05)
            if msg is not None and msg.get_type() == "PARAM_VALUE" and self._from_vehicle(msg) \
                    and 0 <= msg.param_index < msg.param_count:
                if msg.param_index not in by_index:
                    last_progress = time.monotonic()
                    next_ask = last_progress + PARAM_RESEND_S      # while values flow, wait for the rest
                by_index[msg.param_index] = (msg.param_id, param_value(msg))
                total = msg.param_count
        return dict(by_index[i] for i in range(total))


def extension_u32(msg) -> int | None:
    """The uint32 the vehicle appends after the fields this pymavlink dialect knows (MISSION_ACK.opaque_id,
    MISSION_CURRENT.mission_id: the plan id; autopilot/mavlink/mission.py), or None if the frame has none."""
    buf = getattr(msg, "_msgbuf", None)
    if buf is None or len(buf) < 10 or buf[0] != 0xFD:
        return None
    size = type(msg).unpacker.size
    plen = buf[1]
    if plen <= size:
        return None
    payload = bytes(buf[10:10 + plen]).ljust(size + 4, b"\0")
    return struct.unpack_from("<I", payload, size)[0]


def _to_int(v: float, scale: float = LOCAL_XY_SCALE) -> int:
    """MISSION_ITEM_INT x, y: v * scale rounded; NaN has no int: 0."""
    return 0 if not math.isfinite(v) else int(round(v * scale))


def as_sent(it: MissionItem, use_int: bool = True) -> MissionItem:
    """The item as the vehicle receives it: x, y of a local frame in MISSION_ITEM_INT as 1e-4 m integers
    (NaN as 0), other frames as integers, floats as float32 (current is not part of a mission)."""
    f32 = lambda v: float(np.float32(v))     # noqa: E731
    if use_int:
        scale = LOCAL_XY_SCALE if it.frame in LOCAL_FRAMES else 1.0
        x, y = _to_int(it.x, scale) / scale, _to_int(it.y, scale) / scale
    else:
        x, y = f32(it.x), f32(it.y)
    return MissionItem(it.seq, it.frame, it.command, 0, it.autocontinue, f32(it.param1), f32(it.param2),
                       f32(it.param3), f32(it.param4), x, y, f32(it.z))


def mission_difference(stored: list[MissionItem], sent: list[MissionItem]) -> str:
    """'' if the two missions are the same item for item (x, y within about half a 1e-4 m step, the rest exactly,
    NaN equal to NaN, `current` ignored); else what differs first."""
    if len(stored) != len(sent):
        return f"{len(stored)} items stored, {len(sent)} sent"
    for a, b in zip(stored, sent):
        for name in ("seq", "frame", "command", "autocontinue", "param1", "param2", "param3", "param4", "x", "y", "z"):
            va, vb = float(getattr(a, name)), float(getattr(b, name))
            if va == vb or (math.isnan(va) and math.isnan(vb)):
                continue
            tol = 0.6 / LOCAL_XY_SCALE if name in ("x", "y") else 0.0     # half a step, and rounding
            if not abs(va - vb) <= tol:
                return f"item {b.seq} {name}: stored {va!r}, sent {vb!r}"
    return ""
