"""Replay a telemetry MCAP file onto the bus, byte for byte, paced by its sim time.

Each message goes out on its original key (its channel topic) with its original payload bytes,
so ``t_us`` and ``seq`` are those of the original run and a capture of the replay can be compared
to the original file message for message. Order is file order (the order the capture received).
"""
from __future__ import annotations

import argparse
import json
import re
import sys
import time

import zenoh

from spider_bus import default_endpoint, open_session
from spider_bus.router import drain_to_router

from .logfile import MAGIC, TruncatedLogError, iter_raw

_INSTANCE = re.compile(r"^spider/\d+/")


def _filter(keys):
    if keys is None:
        return lambda topic: True
    exprs = [zenoh.KeyExpr(k) for k in ([keys] if isinstance(keys, str) else keys)]
    cache: dict[str, bool] = {}

    def keep(topic: str) -> bool:
        hit = cache.get(topic)
        if hit is None:
            hit = cache[topic] = any(e.intersects(zenoh.KeyExpr(topic)) for e in exprs)
        return hit
    return keep


def _finalised(path) -> bool:
    """Ends with the MCAP closing magic (the full check happens while reading)."""
    with open(path, "rb") as f:
        f.seek(0, 2)
        if f.tell() < 2 * len(MAGIC):
            return False
        f.seek(-len(MAGIC), 2)
        return f.read() == MAGIC


def replay(in_path, speed: float | None = None, keys=None, connect: str | None = None, *,
           instance: int | None = None, session=None, allow_truncated: bool = False) -> dict:
    """Publish the messages of ``in_path`` on the router at ``connect``.

    speed: None = as fast as possible (the bus still never drops: BLOCK congestion control);
           S > 0 = sim time runs S x real time (log_time differences / S).
    keys: a key expression or a list of them; only matching messages are replayed.
    instance: republish ``spider/<i>/...`` as ``spider/<instance>/...`` (default: unchanged).
    Returns ``{"messages", "per_key", "wall_s", "sim_s"}``.
    """
    if speed is not None and not speed > 0:
        raise ValueError(f"speed must be > 0 or None, got {speed!r}")
    if not allow_truncated and not _finalised(in_path):
        # refuse before publishing anything (iter_raw would only notice after the last readable chunk)
        raise TruncatedLogError(f"{in_path}: not a finalised MCAP file (no footer); "
                                "gcs.telemetry.logfile.recover() salvages it")
    keep = _filter(keys)
    endpoint = connect or default_endpoint(0)
    own = session is None
    session = open_session(endpoint) if own else session
    pubs: dict[str, zenoh.Publisher] = {}
    per_key: dict[str, int] = {}
    t0_log = w0 = None
    last_log = None
    start = time.perf_counter()
    try:
        for channel, _schema, message in iter_raw(in_path, allow_truncated=allow_truncated):
            topic = channel.topic
            if not keep(topic):
                continue
            if instance is not None:
                topic = _INSTANCE.sub(f"spider/{instance}/", topic)
            pub = pubs.get(topic)
            if pub is None:
                pub = pubs[topic] = session.declare_publisher(
                    topic, encoding=zenoh.Encoding.APPLICATION_JSON,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                    reliability=zenoh.Reliability.RELIABLE)
            if speed is not None:
                if t0_log is None:
                    t0_log, w0 = message.log_time, time.perf_counter()
                delay = w0 + (message.log_time - t0_log) / 1e9 / speed - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
            pub.put(message.data)
            per_key[topic] = per_key.get(topic, 0) + 1
            if t0_log is None:
                t0_log = message.log_time
            last_log = message.log_time
    finally:
        if pubs:
            drain_to_router(session)        # close() would drop what is still queued
        for pub in pubs.values():
            pub.undeclare()
        if own:
            session.close()
    return {
        "messages": sum(per_key.values()),
        "per_key": per_key,
        "wall_s": time.perf_counter() - start,
        "sim_s": 0.0 if last_log is None else (last_log - t0_log) / 1e9,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m gcs.telemetry.replay", description=__doc__)
    ap.add_argument("mcap")
    ap.add_argument("--speed", type=float, default=None, help="S x real time (default: as fast as possible)")
    ap.add_argument("--keys", action="append", default=None, help="key expression filter (repeatable)")
    ap.add_argument("--connect", default=None, help=f"router endpoint (default {default_endpoint(0)})")
    ap.add_argument("--instance", type=int, default=None, help="republish under spider/<instance>/")
    args = ap.parse_args(argv)
    print(json.dumps(replay(args.mcap, args.speed, args.keys, args.connect, instance=args.instance)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
