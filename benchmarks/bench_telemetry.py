"""Telemetry bus benchmarks: Zenoh two-process throughput, JSON encode cost, MCAP write cost.

    /work/venv/bin/python benchmarks/bench_telemetry.py [--messages 60000] [--port 0]

Prints one line per figure. The router and the subscriber live in this process; the publisher is
a separate OS process (spider_bus.TelemetryPublisher, RELIABLE + BLOCK), as in the real stack.
"""
from __future__ import annotations

import argparse
import io
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time

import msgspec
from mcap.writer import CompressionType, Writer

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)

from spider_bus import start_router  # noqa: E402
from spider_bus.schemas import SCHEMAS  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def state_payload(i: int) -> dict:
    return {
        "pos_ned_m": [0.12345 + i * 1e-6, -0.5432109, -1.0000123],
        "vel_ned_m_s": [0.0123456, -0.0012345, 0.0001234],
        "euler_rad": [0.00123456, -0.00234567, 0.01234567],
        "rates_rad_s": [0.0123456, 0.0234567, -0.0034567],
        "rotor_rad_s": [1880.1234, 1879.9876, 1880.0123, 1879.8765],
        "force_n": [0.0, 0.0, 0.0],
        "perturbation": {"mass": 1.0, "inertia": 1.0, "thrust": 1.0, "torque": 1.0},
    }


def small_payload(i: int) -> dict:
    """~200 B of JSON once t_us and seq are added."""
    return {"pos_ned_m": [0.12345 + i * 1e-6, -0.5432109, -1.0000123],
            "vel_ned_m_s": [0.0123456, -0.0012345, 0.0001234],
            "euler_rad": [0.00123456, -0.00234567, 0.01234567],
            "rates_rad_s": [0.0123456, 0.0234567, -0.0034567]}


PUBLISHER = r"""
import sys, time
sys.path.insert(0, {root!r})
from spider_bus import TelemetryPublisher
sys.path.insert(0, {here!r})
from bench_telemetry import small_payload
n = {n}
payloads = [small_payload(i) for i in range(1000)]
p = TelemetryPublisher(0, "sitl", {endpoint!r})
t = time.perf_counter()
for i in range(n):
    p.publish("bench", i * 1000, payloads[i % 1000])
dt = time.perf_counter() - t
p.close()
print(f"{{n / dt:.0f}} {{dt:.4f}}", flush=True)
"""


def bench_zenoh(n: int, port: int) -> None:
    endpoint = f"tcp/127.0.0.1:{port or free_port()}"
    router = start_router(endpoint)
    session = router  # subscribe on the router session (a client session beside it can deadlock)
    seqs: list[int] = []
    times: list[float] = []
    decode = msgspec.json.Decoder().decode
    sizes = []
    done = threading.Event()

    def on_sample(sample):
        data = sample.payload.to_bytes()
        for line in data.split(b"\n"):           # the publisher batches samples as JSON Lines
            if not sizes:
                sizes.append(len(line))
            seqs.append(decode(line)["seq"])
            times.append(time.perf_counter())
        if len(seqs) >= n:
            done.set()

    sub = session.declare_subscriber("spider/0/**", on_sample)
    proc = subprocess.Popen([sys.executable, "-c", PUBLISHER.format(root=ROOT, here=HERE, n=n, endpoint=endpoint)],
                            stdout=subprocess.PIPE, text=True)
    try:
        out, _ = proc.communicate(timeout=120)
        done.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        sub.undeclare()
        router.close()
    pub_rate, pub_s = out.split()
    lost = n - len(set(seqs))
    in_order = all(b == a + 1 for a, b in zip(seqs, seqs[1:]))
    recv_rate = (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 else 0.0
    print(f"zenoh 2-process (client publisher process -> router process, subscribed on the router session, RELIABLE+BLOCK): "
          f"{n} msgs of {sizes[0] if sizes else 0} B: publisher {float(pub_rate):,.0f} msg/s "
          f"({1e6 / float(pub_rate):.2f} us/publish), subscriber {recv_rate:,.0f} msg/s, "
          f"received {len(seqs)}, lost {lost}, in order {in_order}")


def timeit(fn, n: int) -> float:
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n * 1e6


def bench_encode(n: int = 50000) -> None:
    enc = msgspec.json.Encoder()
    for name, payload in (("sitl/state", {"t_us": 123456789, "seq": 123456, **state_payload(1)}),
                          ("~200 B", {"t_us": 123456789, "seq": 123456, **small_payload(1)})):
        size = len(enc.encode(payload))
        t_json = timeit(lambda: json.dumps(payload).encode(), n)
        t_json_compact = timeit(lambda: json.dumps(payload, separators=(",", ":")).encode(), n)
        t_msgspec = timeit(lambda: enc.encode(payload), n)
        print(f"encode {name} ({size} B): json.dumps {t_json:.2f} us, json.dumps compact "
              f"{t_json_compact:.2f} us, msgspec {t_msgspec:.2f} us per message "
              f"({t_json / t_msgspec:.1f}x)")


def bench_mcap(n: int = 100000) -> None:
    enc = msgspec.json.Encoder()
    datas = [enc.encode({"t_us": i * 1000, "seq": i, **state_payload(i)}) for i in range(n)]
    schema = json.dumps(SCHEMAS["sitl/state"]).encode()
    for comp in (CompressionType.ZSTD, CompressionType.NONE):
        buf = io.BytesIO()
        t = time.perf_counter()
        w = Writer(buf, chunk_size=1 << 20, compression=comp)
        w.start()
        sid = w.register_schema("spider.sitl.state", "jsonschema", schema)
        cid = w.register_channel("spider/0/sitl/state", "json", sid)
        for i, d in enumerate(datas):
            w.add_message(cid, i * 1_000_000, d, time.time_ns(), i)
        w.finish()
        dt = time.perf_counter() - t
        raw = sum(map(len, datas))
        print(f"mcap write {comp.name}: {dt / n * 1e6:.2f} us per message ({n} x {raw // n} B, "
              f"1 MiB chunks), file {buf.tell() / 1e6:.2f} MB = {buf.tell() / raw * 100:.1f} % of the JSON")


def bench_capture(n: int, port: int) -> None:
    """End to end: publisher process -> router -> gcs.telemetry.capture.Capture -> MCAP (zstd)."""
    from gcs.telemetry.capture import Capture
    endpoint = f"tcp/127.0.0.1:{port or free_port()}"
    router = start_router(endpoint)
    with tempfile.TemporaryDirectory() as tmp:
        cap = Capture(os.path.join(tmp, "bench.mcap"), connect=endpoint)
        proc = subprocess.Popen([sys.executable, "-c", PUBLISHER.format(root=ROOT, here=HERE, n=n, endpoint=endpoint)],
                                stdout=subprocess.PIPE, text=True)
        try:
            t = time.perf_counter()
            out, _ = proc.communicate(timeout=120)
            cap.wait_for(n, 60)
            dt = time.perf_counter() - t
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            report = cap.finish()
            router.close()
        print(f"capture end to end: {n} msgs written in {dt:.2f} s incl. publisher start "
              f"({n / dt:,.0f} msg/s), lost {report['lost']}, complete {report['complete']}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--messages", type=int, default=60000)
    ap.add_argument("--port", type=int, default=0, help="router port (default: a free one)")
    args = ap.parse_args()
    print(f"python {sys.version.split()[0]}, {os.cpu_count()} CPUs")
    bench_zenoh(args.messages, args.port)
    bench_encode()
    bench_mcap()
    bench_capture(args.messages, args.port)


if __name__ == "__main__":
    main()
