"""Cold and warm start of a flight through the stack: a fresh numba cache (a new install) and the same again.

    python benchmarks/bench_cold_start.py [--repeat 3] [--mission missions/paper/altitude_step.waypoints]

Runs `spider-gcs fly MISSION --no-log --no-telemetry` with NUMBA_CACHE_DIR pointing at an empty directory
(cold: everything compiles) and then at the same directory (warm: loaded from the cache), --repeat times
each, and prints the median wall time of the whole command, the compile times the processes report, and
whether any lockstep stall was reported (there must be none).
"""
from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
GCS = Path(sys.executable).with_name("spider-gcs")


def fly(mission: str, cache: Path) -> tuple[float, str]:
    t0 = time.perf_counter()
    res = subprocess.run([str(GCS), "fly", mission, "--no-log", "--no-telemetry", "--instance", "7"],
                         capture_output=True, text=True, timeout=600,
                         env={**os.environ, "NUMBA_CACHE_DIR": str(cache)})
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"fly failed ({res.returncode}):\n{res.stderr[-3000:]}")
    return wall, res.stderr


def compiled(err: str, who: str) -> str:
    m = re.search(rf"spider-{who}: \w+ path compiled in ([\d.]+) s", err)
    return f"{float(m.group(1)):.1f} s" if m else "-"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--mission", default=str(ROOT / "missions" / "paper" / "altitude_step.waypoints"))
    args = ap.parse_args()
    rows = {"cold": [], "warm": []}
    for _ in range(args.repeat):
        with tempfile.TemporaryDirectory() as tmp:
            for kind in ("cold", "warm"):
                wall, err = fly(args.mission, Path(tmp))
                rows[kind].append((wall, compiled(err, "autopilot"), compiled(err, "sitl"), "lockstep stall" in err))
    print(f"{'start':<6} {'fly wall (median)':>18}  autopilot compile  sitl compile  stall reported")
    for kind, runs in rows.items():
        med = statistics.median(w for w, *_ in runs)
        print(f"{kind:<6} {med:>16.1f} s  {', '.join(r[1] for r in runs):>17}  {', '.join(r[2] for r in runs):>12}  "
              f"{any(r[3] for r in runs)}")
    print(f"cold/warm ratio {statistics.median(w for w, *_ in rows['cold']) / statistics.median(w for w, *_ in rows['warm']):.1f}")


if __name__ == "__main__":
    main()
