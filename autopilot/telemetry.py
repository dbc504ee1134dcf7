"""The autopilot's telemetry on the Zenoh bus (keys spider/<i>/autopilot/<topic>).

autopilot/control once per control step: mode, mission item, reference, and per loop the
reference, measurement, error, sliding surface s, switching gain K_a and output; u1..u4 and the
motor commands. autopilot/event for every commander event (state, arming, items reached, world
commands) and every command received on the GCS link.
"""
from __future__ import annotations

import time

import numpy as np

from spider_bus import samples
from spider_bus.publisher import TelemetryPublisher

from . import cascade
from .commander import FlightStack
from .control.laws import CS_BLOCK, CS_E, CS_KA, CS_OUT, CS_S
from .params import AXES, LAW_MASMC, LAW_PID, P

_LAW_GROUP = (0, 0, 1, 2, 2, 2)      # X, Y: POS_CTRL; Z: ALT_CTRL; ROLL, PITCH, YAW: ATT_CTRL
assert AXES == ("X", "Y", "Z", "ROLL", "PITCH", "YAW")     # the order of samples.Loops
# one step's numbers, concatenated: measurement (12), reference (4), cascade diag, controller state (flat,
# axis by axis), motors
_M, _R, _D = 0, 12, 16
_CS = _D + cascade.N_DIAG
_MOTOR = _CS + cascade.N_CS


DEFER_STEPS = 32
DEFER_MAX_AGE_S = 0.005


class AutopilotTelemetry:
    """Control samples are kept as numbers per step and encoded DEFER_STEPS at a time (or after
    DEFER_MAX_AGE_S of wall time): see sitl.telemetry for why. Events go out at once."""

    def __init__(self, instance: int, connect: str | None):
        self.pub = TelemetryPublisher(instance, "autopilot", connect)
        self._steps: list = []           # (t_us, mode, mission_seq, laws, numbers) per control step
        self._oldest = 0.0

    def control(self, t_us: int, st: FlightStack) -> None:
        if not self._steps:
            self._oldest = time.monotonic()
        g = st.params.values
        ex = st.mission_executor
        self._steps.append((t_us, st.state.name, ex.current_seq if ex else -1,
                            (int(g[P.POS_CTRL]), int(g[P.ALT_CTRL]), int(g[P.ATT_CTRL])),
                            np.concatenate((st.measurement, st.reference, st.diag, st.cs.ravel(), st.motor_cmd))))
        if len(self._steps) >= DEFER_STEPS or time.monotonic() - self._oldest >= DEFER_MAX_AGE_S:
            self.flush()

    def flush_if_due(self) -> None:
        if self._steps and time.monotonic() - self._oldest >= DEFER_MAX_AGE_S:
            self.flush()
        self.pub.flush_if_due()

    def flush(self) -> None:
        out = []
        Loop = samples.Loop
        for t_us, mode, mission_seq, laws, numbers in self._steps:
            v = numbers.tolist()
            m, r = v[_M:_M + 12], v[_R:_R + 4]
            d = v[_D:_D + cascade.N_DIAG]
            cs = [v[b:b + CS_BLOCK] for b in range(_CS, _MOTOR, CS_BLOCK)]     # cs[axis][field]
            refs = (r[0], r[1], r[2], d[cascade.D_PHI_REF], d[cascade.D_THETA_REF], r[3])
            meas = (m[0], m[1], -m[2], m[6], m[7], m[8])
            loops = []
            for i, axis_cs in enumerate(cs):
                law = laws[_LAW_GROUP[i]]
                loops.append(Loop(refs[i], meas[i], axis_cs[CS_E], None if law == LAW_PID else axis_cs[CS_S],
                                  axis_cs[CS_KA] if law == LAW_MASMC else None, axis_cs[CS_OUT]))
            out.append(samples.Control(t_us, 0, mode, mission_seq, samples.Reference(r[0], r[1], r[2], r[3]),
                                       samples.Loops(*loops), d[cascade.D_U1:cascade.D_U4 + 1], v[_MOTOR:_MOTOR + 4]))
        self._steps.clear()
        if out:
            self.pub.publish_samples("control", out)

    def event(self, t_us: int, kind: str, detail: str) -> None:
        self.pub.publish("event", t_us, {"kind": kind, "detail": detail})

    def commander_events(self, t_us: int, st: FlightStack) -> None:
        for ev in st.events:                 # peeked: the GCS link drains them
            value = ev.value
            if ev.kind == "state":
                detail = value.name
            elif ev.kind == "world":
                detail = f"command {value.command} params {list(value.params)}"
            else:
                detail = str(value)
            self.event(t_us, ev.kind, detail)

    def close(self) -> None:
        self.flush()
        self.pub.close()
