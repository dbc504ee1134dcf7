"""Process plumbing shared by the SITL and the autopilot."""
from __future__ import annotations

import os
import sys


def pin_main_thread(cpu: int) -> None:
    """Pin only the calling thread to `cpu` (Linux sched_setaffinity of tid 0): threads started
    before, such as Zenoh's I/O threads, keep running on any core."""
    try:
        os.sched_setaffinity(0, {cpu})
    except (OSError, ValueError) as exc:
        print(f"cannot pin to core {cpu}: {exc}", file=sys.stderr)


def keep_helpers_off(cpu: int) -> None:
    """Move the calling thread, and so every thread it starts from now on (Zenoh's I/O runtime),
    to the cores other than `cpu`; pin_main_thread(cpu) afterwards puts the caller back alone on it.
    A no-op on a single-core machine."""
    try:
        others = os.sched_getaffinity(0) - {cpu}
        if others:
            os.sched_setaffinity(0, others)
    except (OSError, ValueError) as exc:
        print(f"cannot keep helper threads off core {cpu}: {exc}", file=sys.stderr)
