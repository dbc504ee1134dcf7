"""The autopilot's telemetry on the Zenoh bus (keys spider/<i>/autopilot/<topic>).

autopilot/control once per control step: mode, mission item, reference, and per loop the
reference, measurement, error, sliding surface s, switching gain K_a and output; u1..u4 and the
motor commands. autopilot/event for every commander event (state, arming, items reached, world
commands) and every command received on the GCS link.
"""
from __future__ import annotations

from spider_bus import samples
from spider_bus.publisher import TelemetryPublisher

from . import cascade
from .commander import FlightStack
from .control.laws import CS_BLOCK, CS_E, CS_KA, CS_OUT, CS_S
from .params import AXES, LAW_MASMC, LAW_PID, P

_LAW_GROUP = (0, 0, 1, 2, 2, 2)      # X, Y: POS_CTRL; Z: ALT_CTRL; ROLL, PITCH, YAW: ATT_CTRL


class AutopilotTelemetry:
    def __init__(self, instance: int, connect: str | None):
        self.pub = TelemetryPublisher(instance, "autopilot", connect)

    def control(self, t_us: int, st: FlightStack) -> None:
        m = st.measurement.tolist()       # plain floats once (hot: every control step)
        r = st.reference.tolist()
        d = st.diag.tolist()
        cs = st.cs.tolist()
        g = st.params.values
        refs = (r[0], r[1], r[2], d[cascade.D_PHI_REF], d[cascade.D_THETA_REF], r[3])
        meas = (m[0], m[1], -m[2], m[6], m[7], m[8])
        laws = (int(g[P.POS_CTRL]), int(g[P.ALT_CTRL]), int(g[P.ATT_CTRL]))
        loops = []
        for i in range(len(AXES)):
            law = laws[_LAW_GROUP[i]]
            b = i * CS_BLOCK
            loops.append(samples.Loop(refs[i], meas[i], cs[b + CS_E], None if law == LAW_PID else cs[b + CS_S],
                                      cs[b + CS_KA] if law == LAW_MASMC else None, cs[b + CS_OUT]))
        ex = st.mission_executor
        self.pub.publish_samples("control", [samples.Control(
            t_us, 0, st.state.name, ex.current_seq if ex else -1, samples.Reference(r[0], r[1], r[2], r[3]),
            samples.Loops(*loops), d[cascade.D_U1:cascade.D_U4 + 1], st.motor_cmd.tolist())])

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
        self.pub.close()
