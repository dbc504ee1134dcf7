"""MAVLink 2 message signing on the ground links (mavlink.io "Message Signing").

The key is SHA-256 of a passphrase, as MAVProxy's `signing setup` / `signing key` derive it. With a
key, every frame the vehicle sends is signed (link id 0), and an incoming message is acted on only
with a valid signature from a stream (link id, system, component) whose timestamp has not gone
back, nor starts more than a minute behind ours (pymavlink's check, the spec's rules); the one
unsigned message accepted is HEARTBEAT, which makes a ground station a peer and is never acted on.
Refusals are counted. The timestamp (10 us units since 2015-01-01) is the larger of the wall clock
and the one saved in the state file, and is saved again when the link closes, so a restarted
vehicle never reuses a timestamp. SETUP_SIGNING (addressed to the vehicle, and signed when a key is
in force) sets a new key and timestamp (refused when the timestamp is over a day ahead of the wall clock:
a signature carries 48 bits of it); an all-zero key with timestamp 0 turns signing off.
"""
from __future__ import annotations

import hashlib
import os
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

SIGNING_EPOCH_UNIX_S = 1420070400          # 2015-01-01, the spec's timestamp origin
TIMESTAMP_UNITS_PER_S = 100_000            # 10 us
MAX_AHEAD_OF_WALL = 86_400 * TIMESTAMP_UNITS_PER_S    # SETUP_SIGNING: at most a day ahead of our clock
UNSIGNED_ALLOWED = frozenset({mavlink.MAVLINK_MSG_ID_HEARTBEAT})


def key_of_passphrase(passphrase: str) -> bytes:
    """The 32-byte secret key of a passphrase (SHA-256, as MAVProxy's passphrase_to_key)."""
    return hashlib.sha256(passphrase.encode("ascii")).digest()


def wall_timestamp() -> int:
    """Now as a signing timestamp (10 us units since 2015-01-01)."""
    return int((max(time.time(), SIGNING_EPOCH_UNIX_S) - SIGNING_EPOCH_UNIX_S) * TIMESTAMP_UNITS_PER_S)


def default_state_file(instance: int) -> Path:
    base = Path(os.environ.get("XDG_STATE_HOME") or Path.home() / ".local" / "state")
    return base / "rolling-spider-sitl" / f"signing-timestamp-i{instance}"


class TimestampStore:
    """The last signing timestamp used, in a file (one integer)."""

    def __init__(self, path: Path):
        self.path = Path(path)

    def load(self) -> int:
        try:
            return int(self.path.read_text().strip())
        except (OSError, ValueError):
            return 0

    def save(self, timestamp: int) -> None:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            tmp = self.path.with_suffix(".tmp")
            tmp.write_text(f"{int(timestamp)}\n")
            os.replace(tmp, self.path)
        except OSError:
            pass       # a read-only home: the wall clock still moves the timestamp on


def allow_unsigned(mav, msg_id: int) -> bool:
    return msg_id in UNSIGNED_ALLOWED


def start_timestamp(store: TimestampStore | None, initial: int = 0) -> int:
    """The timestamp to sign with from now: never behind the wall clock, the saved one or `initial`."""
    return max(wall_timestamp(), store.load() + 1 if store else 0, initial)


class SigningProtocol:
    """SETUP_SIGNING: a new key and initial timestamp, or (all-zero key, timestamp 0) signing off."""

    handles = frozenset({"SETUP_SIGNING"})

    def __init__(self, transport, store: TimestampStore | None):
        self.transport = transport
        self.store = store

    def handle(self, msg, reply, now: float) -> None:
        if msg.initial_timestamp > wall_timestamp() + MAX_AHEAD_OF_WALL:
            # the 48 bits of a signature's timestamp last until 2104; one far ahead would run them out
            self.transport.statustext("signing setup refused: timestamp over a day ahead")
            return
        key = bytes(msg.secret_key)
        if not any(key) and msg.initial_timestamp == 0:
            self.save()
            self.transport.disable_signing()
            self.transport.statustext("signing disabled")
            return
        self.transport.enable_signing(key, start_timestamp(self.store, int(msg.initial_timestamp)))
        self.save()
        self.transport.statustext("signing key set")

    def save(self) -> None:
        if self.store is not None and self.transport.signing:
            self.store.save(self.transport.signing_timestamp())
