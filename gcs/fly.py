"""The mission script: upload, arm, start, disturb on schedule, follow progress, land, evaluate.

Times are sim time from the vehicle's streams (time_boot_ms). t = 0 is the first control step
flown in MISSION mode: the first LOCAL_POSITION_NED after the HEARTBEAT that first shows the
MISSION custom mode (the autopilot sends that heartbeat in the same step, before the streams).
This is the same origin as the in-process runner's, so the indexes can be compared directly.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from autopilot.mission_item import MissionItem
from spider_link.contract import MAV_CMD_USER_1, PX4_MODE_MISSION

from .experiments import Samples
from .vehicle_client import LinkError, VehicleClient, mavlink


@dataclass(frozen=True)
class ScheduledDisturbance:
    at_s: float
    force_n: tuple[float, float, float]
    duration_s: float

    @classmethod
    def parse(cls, text: str) -> "ScheduledDisturbance":
        """'AT,FX,FY,FZ,DUR' (s after mission start, N NED, s)."""
        parts = text.split(",")
        if len(parts) != 5:
            raise ValueError(f"--disturb {text!r}: expected AT,FX,FY,FZ,DUR")
        try:
            at, fx, fy, fz, dur = (float(p) for p in parts)
        except ValueError:
            raise ValueError(f"--disturb {text!r}: every field must be a number") from None
        if not all(np.isfinite([at, fx, fy, fz, dur])) or at < 0 or dur < 0:
            raise ValueError(f"--disturb {text!r}: times must be finite and >= 0")
        return cls(at, (fx, fy, fz), dur)


@dataclass
class FlightLog:
    t_ms: list[int] = field(default_factory=list)
    pos: list[tuple[float, float, float]] = field(default_factory=list)
    ref: dict[int, tuple[float, float, float]] = field(default_factory=dict)
    reached: list[int] = field(default_factory=list)
    t0_ms: int | None = None
    completed: bool = False
    acks: list[str] = field(default_factory=list)

    def samples(self) -> Samples:
        """Samples from mission start, each position paired with the reference of the same step."""
        t, pos, refs = [], [], []
        last_ref = (0.0, 0.0, 0.0)
        for tm, p in zip(self.t_ms, self.pos):
            last_ref = self.ref.get(tm, last_ref)
            if self.t0_ms is not None and tm >= self.t0_ms:
                t.append((tm - self.t0_ms) * 1e-3)
                pos.append(p)
                refs.append(last_ref)
        t_a, p_a, r_a = np.array(t), np.array(pos).reshape(-1, 3), np.array(refs).reshape(-1, 3)
        return Samples(t_a, p_a[:, 0], p_a[:, 1], -p_a[:, 2], r_a[:, 0], r_a[:, 1], -r_a[:, 2])


def fly_mission(client: VehicleClient, items: list[MissionItem], disturbances=(), stream_interval_us: int = 5000,
                timeout_s: float = 600.0, progress=None, world_commands=()) -> FlightLog:
    """Fly `items` on a connected, disarmed vehicle; returns the log (completed = landed, disarmed, all reached).

    world_commands: (command, params) sent before arming (e.g. USER_2 perturbation).
    """
    log = FlightLog()
    state = {"mission_seen": False, "armed_seen": False}

    def on_msg(msg):
        kind = msg.get_type()
        if kind == "LOCAL_POSITION_NED":
            log.t_ms.append(msg.time_boot_ms)
            log.pos.append((msg.x, msg.y, msg.z))
            if state["mission_seen"] and log.t0_ms is None:
                log.t0_ms = msg.time_boot_ms
        elif kind == "POSITION_TARGET_LOCAL_NED":
            log.ref[msg.time_boot_ms] = (msg.x, msg.y, msg.z)
        elif kind == "HEARTBEAT" and msg.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1:
            armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            if armed and msg.custom_mode == PX4_MODE_MISSION:
                state["mission_seen"] = True
            state["armed_seen"] |= armed
            state["armed"] = armed
        elif kind == "MISSION_ITEM_REACHED":
            if not log.reached or log.reached[-1] != msg.seq:
                log.reached.append(msg.seq)
                if progress:
                    progress(msg.seq, len(items))

    client.handlers.append(on_msg)
    try:
        for msg_id in (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED):
            client.set_message_interval(msg_id, stream_interval_us)
        client.upload_mission(items)
        for command, params in world_commands:
            client.command(command, *params)
        client.arm()
        client.command(mavlink.MAV_CMD_MISSION_START, 0, len(items) - 1)
        pending = sorted(disturbances, key=lambda d: d.at_s)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            client.pump(0.05)
            if pending and log.t0_ms is not None and log.t_ms and (log.t_ms[-1] - log.t0_ms) * 1e-3 >= pending[0].at_s:
                d = pending.pop(0)
                client.command(MAV_CMD_USER_1, *d.force_n, d.duration_s)
                log.acks.append(f"USER_1 {d.force_n} N for {d.duration_s} s at t={d.at_s} s: accepted")
            if state["armed_seen"] and not state.get("armed", True) and log.reached:
                break
        else:
            raise LinkError(f"mission not finished after {timeout_s:g} s (reached {log.reached})")
        log.completed = log.reached == list(range(len(items)))
        return log
    finally:
        client.handlers.remove(on_msg)
