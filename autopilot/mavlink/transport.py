"""The GCS link's transport: UDP endpoints, their peers, framing, outboxes and sequence numbers.

Two endpoints after PX4 SITL (spider_link.contract.instance_ports): the ground-station link (bound
18570+i, talks to 14550) and the API link (bound 14580+i, talks to 14540+i). A ground station is
known by its traffic: every address that sends a valid MAVLink message on an endpoint joins that
endpoint's peers and receives its streams and broadcasts until it has been silent for
PEER_TIMEOUT_S; the endpoint's default remote (14550 or 14540+i) always receives them. Garbage does
not make a peer. Each endpoint has its own sequence numbers; frames queued on a channel go out
together in one datagram per address (MAVLink allows several frames a datagram), at the latest after
OUTBOX_MAX_AGE_S or when OUTBOX_MAX_BYTES have collected.

A peer that asks for streams of its own (streams.py) gets a channel of its own: its own outbox and
sequence numbers, so one client's stream requests never change another's. No protocol lives here: `Transport.receive` yields parsed messages with the `Reply` that answers
their sender, and the protocols (streams, commands, params, mission) decide what they mean. Times
come from the injected clock (seconds, monotonic): the wall clock in the process, a fake one in tests.
"""
from __future__ import annotations

import hashlib
import socket
import struct
from collections import namedtuple
from dataclasses import dataclass
from typing import Callable, Iterator

from fastcrc import crc16
from pymavlink.dialects.v20 import common as mavlink

from spider_link.fastlink import STREAM_MESSAGES, FastLink

from .signing import allow_unsigned

OUTBOX_MAX_BYTES = 1200      # one datagram stays below a 1500-byte MTU
OUTBOX_MAX_AGE_S = 0.002     # a queued frame waits at most this long
PEER_TIMEOUT_S = 5.0         # a peer silent this long (5 heartbeats at 1 Hz) stops receiving streams
BAD_FRAME_LOG_FIRST = 10     # bad input is logged this many times, then every 1000th
REPLAY_WINDOW_10US = 6_000_000   # signing: a new stream may start at most 60 s behind our timestamp (the spec's)
_HEADER_V2 = struct.Struct("<BBBBBBBHB")

Fast = namedtuple("Fast", "cls values")      # a message the fast codec packs: its class and field values
Extended = namedtuple("Extended", "msg extension")   # a pymavlink message plus extension bytes it lacks


class _Parser(mavlink.MAVLink):
    """pymavlink's parser with the signature checked before the timestamp: pymavlink records a stream's
    timestamp before it compares signatures, so one forged frame with a future timestamp would make
    every genuine frame of that stream look replayed."""

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        sig = self.signing
        if hashlib.sha256(sig.secret_key + bytes(msgbuf[:-6])).digest()[:6] != bytes(msgbuf[-6:]):
            return False
        tlow, thigh = self.mav_sign_unpacker.unpack(msgbuf[-12:-6])
        timestamp = tlow + (thigh << 32)
        stream = (msgbuf[-13], srcSystem, srcComponent)
        last = sig.stream_timestamps.get(stream)
        if last is not None and timestamp <= last:
            return False                                  # replayed, or out of order
        if last is None and timestamp + REPLAY_WINDOW_10US < sig.timestamp:
            return False                                  # a new stream that starts too far back
        sig.stream_timestamps[stream] = timestamp
        sig.timestamp = max(sig.timestamp, timestamp)
        return True


class Channel:
    """Frames on their way to one or more addresses: an outbox and the sequence numbers they carry."""

    __slots__ = ("outbox", "seq", "__weakref__")

    def __init__(self, seq: int = 0):
        self.outbox = bytearray()
        self.seq = seq


@dataclass
class Peer:
    """A ground station or API client, known by the address it sends from. It shares its endpoint's
    channel until it asks for streams of its own (then `channel` is its own: its own rates and seq)."""

    addr: tuple[str, int]
    last_heard_s: float
    channel: Channel | None = None


class Endpoint:
    """One UDP socket: its peers and its channels (the shared one, and those of peers with streams of their own)."""

    def __init__(self, name: str, sock: socket.socket, default_remote: tuple[str, int]):
        self.name = name
        self.sock = sock
        self.default_remote = default_remote
        self.peers: dict[tuple[str, int], Peer] = {}
        self.shared = Channel()
        self.channels: list[Channel] = [self.shared]        # the shared one first

    def channel_of(self, addr) -> Channel:
        peer = self.peers.get(addr)
        return peer.channel if peer is not None and peer.channel is not None else self.shared

    def own_channel(self, addr) -> Channel:
        """The peer's own channel, made on first use; its seq continues the shared one's (no jump at the switch)."""
        peer = self.peers[addr]
        if peer.channel is None:
            peer.channel = Channel(self.shared.seq)
            self.channels.append(peer.channel)
        return peer.channel

    def forget_silent(self, now: float) -> None:
        """Peers silent for PEER_TIMEOUT_S are forgotten, with their own channels; the default remote, which
        always receives, keeps its own (a script that never sends HEARTBEAT keeps the rates it asked for)."""
        for addr, peer in list(self.peers.items()):
            if now - peer.last_heard_s > PEER_TIMEOUT_S and addr != self.default_remote:
                del self.peers[addr]
                if peer.channel is not None:
                    self.channels.remove(peer.channel)

    def shared_targets(self) -> list[tuple[str, int]]:
        """Who receives the shared channel: the default remote and every peer without its own channel."""
        default = self.peers.get(self.default_remote)
        out = [self.default_remote] if default is None or default.channel is None else []
        out.extend(addr for addr, peer in self.peers.items() if peer.channel is None and addr != self.default_remote)
        return out


class Reply:
    """Where a request came from; calling it sends a message back there at once (after whatever was
    queued on its endpoint before it, so replies never overtake the streams)."""

    __slots__ = ("endpoint", "addr", "sysid", "compid", "_send")

    def __init__(self, endpoint: Endpoint, addr: tuple[str, int], sysid: int, compid: int,
                 send: Callable[[Endpoint, tuple[str, int], object], None]):
        self.endpoint = endpoint
        self.addr = addr
        self.sysid = sysid
        self.compid = compid
        self._send = send

    def __call__(self, msg) -> None:
        self._send(self.endpoint, self.addr, msg)

    def same_peer(self, other: "Reply") -> bool:
        """The same system and component, from the same address on the same endpoint."""
        return (self.endpoint is other.endpoint and self.addr == other.addr
                and self.sysid == other.sysid and self.compid == other.compid)


class Transport:
    """The endpoints of one vehicle and how messages become bytes and back."""

    def __init__(self, sysid: int, compid: int, endpoints: list[tuple[str, tuple[str, int], tuple[str, int]]],
                 clock: Callable[[], float], log: Callable[[str], None]):
        """endpoints: (name, bound address, default remote) each."""
        self.sysid = sysid
        self.compid = compid
        self.clock = clock
        self.log = log
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._rx = _Parser(None, srcSystem=sysid, srcComponent=compid)
        self._rx.robust_parsing = True
        self._fast = FastLink(sysid, compid, STREAM_MESSAGES)
        self.endpoints: list[Endpoint] = []
        try:
            for name, local, remote in endpoints:
                self.endpoints.append(Endpoint(name, self._bind(local), remote))
        except OSError:
            self.close()
            raise
        self.bad_frames = 0
        self.signing_refused = 0       # unsigned (but HEARTBEAT), badly signed or replayed messages, with a key
        self._last_flush_s = 0.0

    @staticmethod
    def _bind(local: tuple[str, int]) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind(local)
        except OSError:
            sock.close()
            raise
        sock.setblocking(False)
        return sock

    def sockets(self) -> list[socket.socket]:
        return [ep.sock for ep in self.endpoints]

    # ---- encoding -------------------------------------------------------------------------------
    # ---- signing --------------------------------------------------------------------------------
    @property
    def signing(self) -> bool:
        return self.mav.signing.sign_outgoing

    def enable_signing(self, key: bytes, timestamp: int) -> None:
        """Sign every frame sent; act only on signed messages (signing.py has the rules)."""
        sig = self.mav.signing
        sig.secret_key = bytes(key)
        sig.sign_outgoing = True
        sig.allow_unsigned_callback = allow_unsigned
        sig.link_id = 0
        sig.timestamp = max(sig.timestamp, int(timestamp))
        sig.stream_timestamps.clear()
        self._rx.signing = sig                 # one state: what we hear moves the timestamp we send with

    def disable_signing(self) -> None:
        sig = self.mav.signing
        sig.secret_key = None
        sig.sign_outgoing = False
        sig.allow_unsigned_callback = None

    def signing_timestamp(self) -> int:
        return self.mav.signing.timestamp

    def _sign(self, frame: bytes) -> bytes:
        """frame (header with the signed flag, payload, CRC) followed by its 13-byte signature."""
        sig = self.mav.signing
        tail = struct.pack("<BQ", sig.link_id, sig.timestamp)[:7]
        sig.timestamp += 1
        return frame + tail + hashlib.sha256(sig.secret_key + frame + tail).digest()[:6]

    # ---- encoding -------------------------------------------------------------------------------
    def encode(self, ch: Channel, msg) -> bytes:
        """Frame bytes of a message (pymavlink, Fast or Extended) with the channel's sequence number."""
        if isinstance(msg, Fast):
            if self.mav.signing.sign_outgoing:          # the fast codec does not sign: pymavlink does
                self.mav.seq = ch.seq
                data = msg.cls(*msg.values).pack(self.mav)
            else:
                self._fast.seq = ch.seq
                data = self._fast.pack(msg.cls, *msg.values)
        elif isinstance(msg, Extended):
            data = self._pack_extended(ch.seq, msg.msg, msg.extension)
        else:
            self.mav.seq = ch.seq
            data = msg.pack(self.mav)
        ch.seq = (ch.seq + 1) & 0xFF
        return data

    def _pack_extended(self, seq: int, msg, extension: bytes) -> bytes:
        """A MAVLink 2 frame of msg with extension field bytes appended after the fields the dialect knows.

        The payload is the dialect's full payload, then the extension bytes, trailing zeros trimmed (as
        MAVLink 2 does); the CRC extra covers only the base fields, so it is the dialect's."""
        self.mav.seq = seq
        frame = msg.pack(self.mav)
        plen = frame[1]
        payload = bytes(frame[10:10 + plen]).ljust(msg.unpacker.size, b"\0") + extension
        n = len(payload)
        while n > 1 and payload[n - 1] == 0:
            n -= 1
        mid = msg.id
        signed = self.mav.signing.sign_outgoing
        incompat = mavlink.MAVLINK_IFLAG_SIGNED if signed else 0
        head = _HEADER_V2.pack(0xFD, n, incompat, 0, seq, self.sysid, self.compid, mid & 0xFFFF, mid >> 16)
        body = head + payload[:n]
        frame = body + struct.pack("<H", crc16.mcrf4xx(body[1:] + bytes((msg.crc_extra,))))
        return self._sign(frame) if signed else frame

    # ---- sending --------------------------------------------------------------------------------
    def queue_bytes(self, ep: Endpoint, ch: Channel, data: bytes) -> None:
        ch.outbox += data
        if len(ch.outbox) >= OUTBOX_MAX_BYTES:
            self.flush_endpoint(ep, self.clock())

    def broadcast(self, msg, now: bool = False) -> None:
        """To everyone on every endpoint, in order with the streams; now=True sends it at once."""
        for ep in self.endpoints:
            for ch in ep.channels:
                self.queue_bytes(ep, ch, self.encode(ch, msg))
        if now:
            self.flush()

    def statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        """An operator message (refusals and their reasons, arming, mission events) on every endpoint, at once."""
        self.broadcast(self.mav.statustext_encode(severity, text.encode()[:50]), now=True)

    def send_reply(self, ep: Endpoint, addr, msg) -> None:
        """To one address only, at once, after whatever was queued for it before (so it never overtakes
        the streams), with the sequence numbers of the channel it receives."""
        self.flush_endpoint(ep, self.clock())
        self._sendto(ep, addr, self.encode(ep.channel_of(addr), msg))

    def _sendto(self, ep: Endpoint, addr, data: bytes) -> None:
        try:
            ep.sock.sendto(data, addr)
        except OSError:
            pass        # nobody listening yet: a ground station may come later

    def flush_endpoint(self, ep: Endpoint, now: float) -> None:
        ep.forget_silent(now)
        shared = ep.shared
        if shared.outbox:
            data = bytes(shared.outbox)
            shared.outbox.clear()
            for addr in ep.shared_targets():
                self._sendto(ep, addr, data)
        for peer in ep.peers.values():
            ch = peer.channel
            if ch is not None and ch.outbox:
                data = bytes(ch.outbox)
                ch.outbox.clear()
                self._sendto(ep, peer.addr, data)

    def flush(self) -> None:
        """Send every channel's queued frames, one datagram per address."""
        now = self.clock()
        for ep in self.endpoints:
            self.flush_endpoint(ep, now)
        self._last_flush_s = now

    def flush_if_old(self, now: float) -> None:
        """Flush when the oldest queued frame may be OUTBOX_MAX_AGE_S old. In lockstep a frame takes ~0.1 ms
        of wall time: sending every step's few stream messages on their own would wake the client far more
        than needed; in real time (5 ms a step) this still flushes every step."""
        if now - self._last_flush_s >= OUTBOX_MAX_AGE_S:
            self.flush()

    # ---- receiving ------------------------------------------------------------------------------
    def receive(self) -> Iterator[tuple[object, Reply]]:
        """Every message waiting on every endpoint, with the Reply that answers its sender.

        Frames of our own system and component (echoed back by a router) are dropped; a sender of a valid
        message becomes (or stays) a peer of its endpoint, HEARTBEAT included; BAD_DATA is counted."""
        for ep in self.endpoints:
            while True:
                received = self._recv(ep)
                if received is None:
                    break
                data, addr = received
                for msg in self._parse_datagram(data, ep, addr):
                    if msg.get_type() == "BAD_DATA":
                        reason = getattr(msg, "reason", "")
                        if reason == "Invalid signature":
                            self.signing_refused += 1
                            if self.signing_refused <= BAD_FRAME_LOG_FIRST or self.signing_refused % 1000 == 0:
                                self.log(f"message refused on {ep.name} link from {addr}: unsigned, wrongly "
                                         f"signed or replayed ({self.signing_refused} so far)")
                        else:
                            self.bad(f"bad MAVLink data on {ep.name} link: {reason}")
                        continue
                    sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
                    if sysid == self.sysid and compid == self.compid:
                        continue
                    self._heard(ep, addr)
                    yield msg, Reply(ep, addr, sysid, compid, self.send_reply)

    @staticmethod
    def _recv(ep: Endpoint) -> tuple[bytes, tuple[str, int]] | None:
        """The next datagram waiting on ep and its sender, or None."""
        try:
            return ep.sock.recvfrom(65536)
        except OSError:           # nothing waiting (BlockingIOError) or the socket is gone
            return None

    def _heard(self, ep: Endpoint, addr) -> None:
        now = self.clock()
        peer = ep.peers.get(addr)
        if peer is None:
            ep.peers[addr] = Peer(addr, now)
        else:
            peer.last_heard_s = now

    def _parse_datagram(self, data: bytes, ep: Endpoint, addr) -> list:
        """The messages of one datagram. A UDP datagram holds whole frames, so the parser starts clean for
        each one and a frame cut short at its end is reported, not kept to swallow the next datagram."""
        rx = self._rx
        rx.buf = bytearray()
        rx.buf_index = 0
        rx.expected_length = mavlink.HEADER_LEN_V1 + 2
        try:
            msgs = rx.parse_buffer(data) or []
        except Exception as exc:
            self.bad(f"bad MAVLink data on {ep.name} link from {addr}: unparsable datagram: {exc}")
            return []
        if rx.buf_len() > 0:
            self.bad(f"bad MAVLink data on {ep.name} link from {addr}: frame cut short ({rx.buf_len()} bytes)")
        return msgs

    def bad(self, text: str) -> None:
        """Count bad input (and log the first few, then every 1000th)."""
        self.bad_frames += 1
        if self.bad_frames <= BAD_FRAME_LOG_FIRST or self.bad_frames % 1000 == 0:
            self.log(text)

    def close(self) -> None:
        for ep in self.endpoints:
            ep.sock.close()
