"""A first flight on a cold numba cache (a fresh install) compiles before the lockstep clock starts: it says
so once per process and raises no false stall alarm."""
from __future__ import annotations

import re

from stackutil import BIN, MISSIONS, run, wait_no_processes  # tests/integration is on sys.path


def test_a_cold_start_compiles_first_and_reports_no_stall(instance, tmp_path):
    env_cache = tmp_path / "numba-cache"                        # empty: everything compiles
    res = run([str(BIN / "spider-gcs"), "fly", str(MISSIONS / "paper" / "altitude_step.waypoints"), "--no-log",
               "--no-telemetry", "--instance", str(instance)], timeout_s=300, cwd=tmp_path,
              env={"NUMBA_CACHE_DIR": str(env_cache)})
    err = res.stderr
    assert res.returncode == 0, f"exit {res.returncode}\n{res.stdout}\n{err}"
    assert re.search(r"spider-autopilot: compiling the control path \(first run only", err), err
    assert re.search(r"spider-sitl: compiling the frame path \(first run only", err), err
    assert "lockstep stall" not in err and re.search(r"spider-sitl: exit: .*\bstalls 0\b", err), err
    assert "simulator silent" not in err, err
    assert any(env_cache.rglob("*.nbi")), "nothing was cached"
    assert wait_no_processes(instance, 5.0) == {}
