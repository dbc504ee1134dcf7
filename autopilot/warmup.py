"""Compile (or load from numba's cache) the whole control path before the lockstep clock starts.

Numba compiles a function at its first call, and a cold cache (a fresh install) costs seconds: done
during the first frames, it stalls the lockstep and the simulator reports the autopilot as slow or
paused. `warm_up` runs every compiled function of a flight once, with the argument types of the real
calls, on throwaway objects: a flight stack that arms, takes off, switches a law (the bumpless
transfer) and lands, and the HIL codec on its real buffers.
"""
from __future__ import annotations

import threading
import time
from typing import Callable

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from spider_link import hil_codec

from .commander import FlightStack
from .estimator import measurement_from_odometry
from .params import LAW_PID, ParamStore

SLOW_S = 0.5        # a warm-up longer than this is a compilation: say so while it runs
_STEPS = 8


def _fly_a_few_steps(control_dt_us: int) -> None:
    st = FlightStack(ParamStore(), control_dt_us)
    ground = np.zeros(12)
    st.update(0, ground)
    st.arm()
    st.takeoff(1.0)
    air = ground.copy()
    air[2] = -0.5
    for k in range(1, _STEPS):
        st.update(k * control_dt_us, air)
    st.set_param("ALT_CTRL", LAW_PID)             # a law switch in flight: the bumpless solvers
    st.update(_STEPS * control_dt_us, air)
    st.land()
    st.update((_STEPS + 1) * control_dt_us, air)


def _codec(hil) -> None:
    """The HIL codec on the client's own buffers (same argument types as its frames)."""
    hil_codec.unpack_sensor_frame(hil._in, 0, hil._scratch, hil._odometry)
    measurement_from_odometry(np.zeros(hil_codec.ODOMETRY_VEC_LEN))
    hil_codec.pack_actuator_frame(hil._out, hil._scratch, 0, hil.sysid, mavlink.MAV_COMP_ID_AUTOPILOT1, 0,
                                  np.zeros(4), hil_codec.MOTOR_CMD_FULL_SCALE)


def warm_up(hil, control_dt_us: int, log: Callable[[str], None]) -> float:
    """Compile everything a flight calls; returns the seconds it took. Logs one line when it is slow."""
    t0 = time.perf_counter()
    note = threading.Timer(SLOW_S, log, args=("compiling the control path (first run only; cached afterwards)",))
    note.daemon = True
    note.start()
    try:
        _codec(hil)
        _fly_a_few_steps(control_dt_us)
    finally:
        note.cancel()
    took = time.perf_counter() - t0
    if took > SLOW_S:
        log(f"control path compiled in {took:.1f} s")
    return took
