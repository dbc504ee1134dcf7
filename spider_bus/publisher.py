"""TelemetryPublisher: the one way sitl and autopilot put samples on the telemetry bus.

Each sample is a JSON object ``{"t_us": <sim time>, "seq": <n>, **payload}`` published on
``spider/<instance>/<source>/<topic>`` with RELIABLE reliability and BLOCK congestion control
(Zenoh's default DROP loses samples under load; BLOCK makes a slow subscriber slow the publisher
down instead). ``seq`` counts from 0 per topic, so a capture can count exactly what it missed.

Encoding cost per message, measured by benchmarks/bench_telemetry.py (Python 3.11, 2 CPUs):
``sitl/state`` (366 B of JSON): ``json.dumps(d).encode()`` 8.7 us, ``msgspec.json.Encoder.encode``
1.1 us (7.7x); a 218 B sample: 7.3 us vs 0.6 us (12x). A whole ``publish()`` of a ~200 B sample
(dict merge + encode + Zenoh put) costs 2.2-3.2 us: 300,000-450,000 samples/s from one process.

The hot topics (sitl/state, sitl/sensors, autopilot/control) go through ``publish_samples``:
msgspec Structs (spider_bus.samples) encoded with one ``encode_lines`` call per batch, about 1.7 us
a state sample with its Python list building, against ~5 us for a dict through ``publish``.

Zenoh keeps no history: a sample put before a subscriber (e.g. a capture) is known to the router
is not delivered to it, so start captures first. (``Publisher.matching_status`` is no help here:
in client mode it is True even with no subscriber anywhere.)

Batching: a put per sample costs a thread wake-up in Zenoh (~8 context switches a lockstep frame
at 1.2 kHz of samples, measured 4x slower flights), so samples are queued per topic and sent as
one payload of JSON Lines (each sample's JSON object, newline-separated; JSON from msgspec never
contains a raw newline) when 16 kB are queued or the oldest is 5 ms (wall) old. Subscribers split
on newlines; a single-sample payload is plain JSON. ``flush()`` sends what is queued.

Closing: call ``close()`` (or use ``with``) before the process exits. It sends what is queued,
waits until the router has read it (``router.drain_to_router``: Zenoh's own close drops what is
still in its transmit queue), undeclares the publishers and closes the session; samples still
queued in a session that is simply dropped at interpreter exit are not guaranteed to leave. An atexit
hook closes a publisher that was not closed, but only for normal interpreter exit, not for
``os._exit`` or a signal that kills the process.
"""
from __future__ import annotations

import atexit
import threading
import time
import weakref

import msgspec
import zenoh

from .keys import default_endpoint, make_key
from .router import drain_to_router, open_session

BATCH_MAX_BYTES = 16 * 1024
BATCH_MAX_AGE_S = 0.005
BATCH_ENCODING = zenoh.Encoding("application/x-ndjson")   # JSON Lines; one line = one sample


def _enc_hook(obj):
    """numpy arrays and numpy scalars (np.float64 is a float already) -> Python lists/numbers."""
    tolist = getattr(obj, "tolist", None)
    if tolist is not None:
        return tolist()
    raise NotImplementedError(f"cannot encode {type(obj).__name__} in telemetry")


def _close_ref(ref):
    pub = ref()
    if pub is not None:
        pub.close()


class TelemetryPublisher:
    """Publishes telemetry samples of one process (``source``) of one vehicle instance."""

    def __init__(self, instance: int, source: str, connect: str | None = None, *,
                 open_timeout_s: float | None = None):
        """Connect to the router at ``connect`` (default: instance's own, ``keys.default_endpoint``).

        Raises spider_bus.BusUnavailable within about ``open_timeout_s`` (default
        ``router.connect_timeout_s()``: 15 s, or SPIDER_ZENOH_TIMEOUT_S) if it cannot be reached.
        """
        make_key(instance, source, "probe")          # validates instance and source
        self.instance = instance
        self.source = source
        self.endpoint = connect or default_endpoint(instance)
        self._session = open_session(self.endpoint, timeout_s=open_timeout_s)
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._seq: dict[str, int] = {}
        self._queued: dict[str, list[bytes]] = {}
        self._queued_bytes = 0
        self._last_flush = time.monotonic()
        self._lock = threading.Lock()
        encoder = msgspec.json.Encoder(enc_hook=_enc_hook)
        self._encode = encoder.encode
        self._encode_lines = encoder.encode_lines
        self._closed = False
        self._atexit = lambda ref=weakref.ref(self): _close_ref(ref)
        atexit.register(self._atexit)

    # -- publishing ---------------------------------------------------------------------------
    def key(self, topic: str) -> str:
        return make_key(self.instance, self.source, topic)

    def _publisher(self, topic: str) -> zenoh.Publisher:
        pub = self._pubs.get(topic)
        if pub is None:
            if self._closed:
                raise RuntimeError("TelemetryPublisher is closed")
            pub = self._session.declare_publisher(
                self.key(topic),
                encoding=BATCH_ENCODING,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
            self._pubs[topic] = pub
            self._seq.setdefault(topic, 0)
        return pub

    def publish(self, topic: str, sim_time_us: int, payload: dict) -> int:
        """Publish ``payload`` (a dict; numpy arrays allowed) stamped with ``sim_time_us``.

        Returns the sample's ``seq``. ``payload`` must not carry ``t_us`` or ``seq`` itself.
        Blocks (never drops) while the link to the router is congested.
        """
        t_us = int(sim_time_us)
        if t_us < 0:
            raise ValueError(f"sim_time_us must be >= 0, got {sim_time_us!r}")
        if "t_us" in payload or "seq" in payload:
            raise ValueError("payload must not contain 't_us' or 'seq': publish() sets them")
        with self._lock:
            if topic not in self._pubs:
                self._publisher(topic)
                self._queued[topic] = []
            seq = self._seq[topic]
            # {"t_us":..,"seq":.., <payload fields>}: splice the stamp in front instead of copying the dict
            body = self._encode(payload)
            data = b'{"t_us":%d,"seq":%d%s' % (t_us, seq, (b"," + body[1:]) if len(body) > 2 else b"}")
            self._queued[topic].append(data)
            self._queued_bytes += len(data) + 1
            self._seq[topic] = seq + 1
            if self._queued_bytes >= BATCH_MAX_BYTES or time.monotonic() - self._last_flush >= BATCH_MAX_AGE_S:
                self._flush_locked()
        return seq

    def publish_samples(self, topic: str, samples: list) -> None:
        """Publish msgspec Structs whose first fields are ``t_us`` (sim time, set by the caller) and
        ``seq`` (assigned here, in order). The hot path: several samples, one encode call, and none
        of publish()'s dict handling (spider_bus.samples defines the Structs, beside the schemas).
        """
        with self._lock:
            if topic not in self._pubs:
                self._publisher(topic)
                self._queued[topic] = []
            seq = self._seq[topic]
            for sample in samples:
                sample.seq = seq
                seq += 1
            self._seq[topic] = seq
            lines = self._encode_lines(samples)           # each line ends in a newline
            self._queued[topic].append(lines[:-1])
            self._queued_bytes += len(lines)
            if self._queued_bytes >= BATCH_MAX_BYTES or time.monotonic() - self._last_flush >= BATCH_MAX_AGE_S:
                self._flush_locked()

    def flush_if_due(self) -> None:
        """Send the queue if its oldest sample waited BATCH_MAX_AGE_S (call it from idle loops)."""
        if self._queued_bytes and time.monotonic() - self._last_flush >= BATCH_MAX_AGE_S:
            self.flush()

    def flush(self) -> None:
        with self._lock:
            self._flush_locked()

    def _flush_locked(self) -> None:
        for topic, samples in self._queued.items():
            if samples:
                self._pubs[topic].put(b"\n".join(samples))
                samples.clear()
        self._queued_bytes = 0
        self._last_flush = time.monotonic()

    def counts(self) -> dict[str, int]:
        """Samples published so far per topic (= the next seq)."""
        with self._lock:
            return dict(self._seq)

    # -- lifetime -----------------------------------------------------------------------------
    def close(self) -> None:
        """Undeclare every publisher and close the session. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._flush_locked()
            self._closed = True
            pubs, self._pubs = list(self._pubs.values()), {}
        try:
            if pubs:
                drain_to_router(self._session)
            for pub in pubs:
                pub.undeclare()
        finally:
            self._session.close()
            atexit.unregister(self._atexit)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
