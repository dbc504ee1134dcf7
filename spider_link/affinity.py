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
