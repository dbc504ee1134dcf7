"""A fast MAVLink 2 codec for the few messages on the hot path of a lockstep frame.

pymavlink's generic pack/parse costs 4-20 us a message; in lockstep every frame crosses the link
twice, so that cost sets the real-time factor. This codec precompiles one struct per message
from pymavlink's own definitions (field order, wire order, array lengths, CRC extra), so the bytes
are exactly pymavlink's (tests check both directions). Messages it does not know, and frames it
cannot read, are left to pymavlink's parser, which reports them as usual.

MAVLink 2 frame: 0xFD, len, incompat, compat, seq, sysid, compid, msgid (3 bytes LE), payload
(trailing zeros trimmed), CRC-16/MCRF4XX over bytes 1.. plus CRC extra; signed frames have a
13-byte signature, which this codec leaves to pymavlink.
"""
from __future__ import annotations

import struct
from collections import namedtuple

from fastcrc import crc16
from pymavlink.dialects.v20 import common as mavlink

_crc = crc16.mcrf4xx
_HEADER = struct.Struct("<BBBBBBBHB")      # magic, len, incompat, compat, seq, sys, comp, msgid lo16, msgid hi8
MAGIC_V2 = 0xFD


def _record_type(cls):
    """A namedtuple of the message's fields that also answers pymavlink's get_type/get_src* calls."""
    base = namedtuple(cls.msgname.title().replace("_", ""), cls.fieldnames)
    name = cls.msgname
    return type(base.__name__, (base,), {
        # no __slots__: the instance __dict__ holds the source ids (tuples take no extra slots)
        "get_type": lambda self: name,
        "get_srcSystem": lambda self: self._src_system,
        "get_srcComponent": lambda self: self._src_component,
        "get_msgId": lambda self: cls.id,
    })


class _Spec:
    __slots__ = ("msg_id", "crc_extra", "struct", "size", "record", "pack_plan", "unpack_plan")

    def __init__(self, cls):
        self.msg_id = cls.id
        self.crc_extra = cls.crc_extra
        self.struct = cls.unpacker                       # "<Q3f4f..." with arrays expanded
        self.size = self.struct.size
        self.record = _record_type(cls)
        # pymavlink lists array_lengths in wire (ordered_fieldnames) order
        lengths = {name: cls.array_lengths[k] for k, name in enumerate(cls.ordered_fieldnames)}
        self.pack_plan = [(cls.fieldnames.index(name), lengths[name]) for name in cls.ordered_fieldnames]
        plan, pos = {}, 0
        for name in cls.ordered_fieldnames:
            n = lengths[name]
            plan[name] = (pos, n)
            pos += max(n, 1)
        self.unpack_plan = [plan[name] for name in cls.fieldnames]


class FastLink:
    def __init__(self, src_system: int, src_component: int, messages=(), ignore=()):
        """messages: the message classes this codec packs and decodes; ignore: message classes whose
        frames `unpack` drops unread (a receiver that has no use for them saves their decoding)."""
        self.src_system = src_system
        self.src_component = src_component
        self.seq = 0
        self.specs = {}
        for cls in messages:
            self.specs[cls.id] = _Spec(cls)
        self.ignored = frozenset(cls.id for cls in ignore)
        self.bad_frames = 0

    def pack(self, cls, *values) -> bytes:
        """Frame for message class cls with field values in its documented (fieldnames) order."""
        spec = self.specs[cls.id]
        flat = []
        for index, n in spec.pack_plan:
            v = values[index]
            if n:
                flat.extend(v)
            else:
                flat.append(v)
        payload = spec.struct.pack(*flat)
        plen = len(payload)
        while plen > 1 and payload[plen - 1] == 0:
            plen -= 1
        mid = spec.msg_id
        head = _HEADER.pack(MAGIC_V2, plen, 0, 0, self.seq, self.src_system, self.src_component, mid & 0xFFFF, mid >> 16)
        self.seq = (self.seq + 1) & 0xFF
        body = head + payload[:plen]
        crc = _crc(body[1:] + bytes((spec.crc_extra,)))
        return body + struct.pack("<H", crc)

    def split(self, data: bytes) -> list:
        """The datagram's frames in order: a record for each fast message, the raw bytes of every other
        frame (or of an unreadable tail)."""
        out = []
        i, n = 0, len(data)
        while i < n:
            if data[i] != MAGIC_V2 or n - i < 12:
                out.append(data[i:])
                break
            end = i + 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
            frame = data[i:min(end, n)]
            known, rest = self.unpack(frame)
            out.extend(rec for _, _, _, rec in known)
            if rest:
                out.append(rest)
            i = end
        return out

    def unpack(self, data: bytes):
        """Split a datagram: (known, rest). known = [(msg_id, sysid, compid, record)] for fast messages
        (a record reads like a pymavlink message: fields as attributes, get_type(), get_srcSystem());
        rest = the bytes of every other frame (for pymavlink), in order."""
        known = []
        rest = bytearray()
        i, n = 0, len(data)
        while i < n:
            if data[i] != MAGIC_V2 or n - i < 12:
                rest += data[i:]
                break
            plen = data[i + 1]
            incompat = data[i + 2]
            end = i + 12 + plen + (13 if incompat & 1 else 0)
            if end > n:
                rest += data[i:]
                break
            mid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
            if mid in self.ignored:
                i = end
                continue
            spec = self.specs.get(mid)
            if spec is None or incompat & 1:
                rest += data[i:end]
                i = end
                continue
            crc_end = i + 10 + plen
            crc = _crc(data[i + 1:crc_end] + bytes((spec.crc_extra,)))
            if crc != (data[crc_end] | (data[crc_end + 1] << 8)):
                self.bad_frames += 1
                rest += data[i:end]          # pymavlink reports the bad CRC
                i = end
                continue
            payload = data[i + 10:crc_end]
            if plen < spec.size:
                payload = payload + bytes(spec.size - plen)
            flat = spec.struct.unpack(payload[:spec.size])
            values = [flat[pos] if cnt == 0 else flat[pos:pos + cnt] for pos, cnt in spec.unpack_plan]
            rec = spec.record(*values)
            rec._src_system = data[i + 5]
            rec._src_component = data[i + 6]
            known.append((mid, rec._src_system, rec._src_component, rec))
            i = end
        return known, bytes(rest)


def parse_datagram(mav, data: bytes) -> tuple[list, int]:
    """pymavlink messages of one datagram, the parser started clean, and the count of bytes left over.

    A UDP datagram carries whole frames: a frame cut short at its end is reported (left over), not
    kept in the parser to swallow the start of the next datagram.
    """
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = mavlink.HEADER_LEN_V1 + 2
    msgs = mav.parse_buffer(data) or []
    return msgs, mav.buf_len()


def decode_in_order(fast: "FastLink", mav, data: bytes) -> tuple[list, int]:
    """Every message of a datagram in the order sent: fast records for the known high-rate messages,
    pymavlink messages for the rest. Returns (messages, bytes left over)."""
    known, rest = fast.unpack(data)
    if not rest:
        return [rec for _, _, _, rec in known], 0
    if not known:
        return parse_datagram(mav, rest)
    out, leftover = [], 0
    for item in fast.split(data):
        if isinstance(item, bytes):
            msgs, left = parse_datagram(mav, item)
            out.extend(msgs)
            leftover += left
        else:
            out.append(item)
    return out, leftover


HIL_MESSAGES = (mavlink.MAVLink_hil_sensor_message, mavlink.MAVLink_odometry_message,
                mavlink.MAVLink_distance_sensor_message, mavlink.MAVLink_hil_actuator_controls_message)
STREAM_MESSAGES = (mavlink.MAVLink_local_position_ned_message, mavlink.MAVLink_position_target_local_ned_message,
                   mavlink.MAVLink_attitude_message)
