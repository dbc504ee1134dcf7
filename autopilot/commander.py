"""Commander: the flight state machine and the flight stack it drives (no I/O).

States and how HEARTBEAT shows them. custom_mode uses PX4's encoding (main mode << 16 |
sub mode << 24), so PX4-aware clients (MAVSDK, QGroundControl) read it unchanged; the armed flag
of base_mode tells DISARMED from ARMED:

    state      custom_mode (PX4)            meaning
    DISARMED   AUTO(4) / READY(1)           motors stopped
    ARMED      AUTO(4) / READY(1)           on the ground, motors at idle (command 10)
    TAKEOFF    AUTO(4) / TAKEOFF(2)         climbing to the takeoff altitude, then HOLD
    MISSION    AUTO(4) / MISSION(4)         flying the uploaded mission
    HOLD       AUTO(4) / LOITER(3)          holding the current reference
    LAND       AUTO(4) / LAND(6)            descending; on touchdown back to ARMED, then auto-disarm

`FlightStack.update(t_us, measurement)` is the whole autopilot for one control step: commander,
mission executor, the cascade of Fig. 3 and the mixer. The autopilot process wraps it with the
MAVLink links; the in-process runner calls it directly, so both fly the same code.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from . import cascade
from .mission import MissionExecutor, WorldCommand
from .mission_item import MAV_FRAME_LOCAL_NED, NAV_LAND, NAV_TAKEOFF, MissionItem
from .params import ParamStore

MOTOR_IDLE_CMD = 10.0
ON_GROUND_ALT_M = 0.02
ON_GROUND_VZ_M_S = 0.05


class State(enum.IntEnum):
    DISARMED = 0
    ARMED = 1
    TAKEOFF = 2
    MISSION = 3
    HOLD = 4
    LAND = 5


PX4_MAIN_AUTO = 4
PX4_SUB = {State.DISARMED: 1, State.ARMED: 1, State.TAKEOFF: 2, State.MISSION: 4, State.HOLD: 3, State.LAND: 6}


def px4_custom_mode(state: State) -> int:
    return (PX4_MAIN_AUTO << 16) | (PX4_SUB[state] << 24)


class Refused(Exception):
    """A command the commander will not carry out now; the message says why (for COMMAND_ACK/STATUSTEXT)."""


@dataclass(frozen=True)
class Event:
    kind: str          # "state", "armed", "reached", "world", "mission_current", "text"
    value: object


def _single_item(command: int, z: float = math.nan) -> MissionItem:
    return MissionItem(0, MAV_FRAME_LOCAL_NED, command, 0, 1, 0.0, 0.0, 0.0, math.nan,
                       math.nan, math.nan, z)


class FlightStack:
    """Commander + mission executor + cascade + mixer for one vehicle."""

    def __init__(self, params: ParamStore | None = None, control_dt_us: int = 5000):
        self.params = params or ParamStore()
        self.control_dt_us = int(control_dt_us)
        self.state = State.DISARMED
        self.mission: list[MissionItem] = []
        self.executor: MissionExecutor | None = None
        self.mission_executor: MissionExecutor | None = None   # the uploaded mission's run
        self.reference = np.zeros(4)          # north, east, altitude [m], yaw [rad]
        self.cs = cascade.new_state(self.params.values)
        self.diag = np.zeros(cascade.N_DIAG)
        self.motor_cmd = np.zeros(4)
        self.measurement: np.ndarray | None = None
        self.time_us = 0
        self.disarm_at_us: int | None = None
        self.events: list[Event] = []

    # ---- commands (each raises Refused with a reason) -------------------------------------------
    def arm(self) -> None:
        if self.state != State.DISARMED:
            return
        if self.measurement is None:
            raise Refused("arming refused: no sensor data from the simulator yet")
        if not self._on_ground():
            raise Refused("arming refused: vehicle is not on the ground")
        self._set_state(State.ARMED)
        self.events.append(Event("armed", True))

    def disarm(self, force: bool = False) -> None:
        if self.state == State.DISARMED:
            return
        if not force and not self._on_ground():
            raise Refused("disarm refused: vehicle is flying (use force)")
        self._set_state(State.DISARMED)
        self.events.append(Event("armed", False))

    def takeoff(self, altitude_m: float) -> None:
        if not (math.isfinite(altitude_m) and 0.1 <= altitude_m <= 100.0):
            raise Refused(f"takeoff altitude {altitude_m!r} m outside [0.1, 100]")
        self._require_armed()
        self._run(State.TAKEOFF, MissionExecutor([_single_item(NAV_TAKEOFF, -altitude_m)]))

    def land(self) -> None:
        self._require_armed()
        if self.state in (State.ARMED, State.LAND):
            return
        self._run(State.LAND, MissionExecutor([_single_item(NAV_LAND)]))

    def hold(self) -> None:
        self._require_armed()
        if self.state in (State.ARMED, State.HOLD):
            return
        self.executor = None
        self._set_state(State.HOLD)

    def start_mission(self, first: int = 0) -> None:
        self._require_armed()
        if not self.mission:
            raise Refused("mission start refused: no mission uploaded")
        if not 0 <= first < len(self.mission):
            raise Refused(f"mission start refused: item {first} not in 0..{len(self.mission) - 1}")
        executor = MissionExecutor(list(self.mission))
        self.mission_executor = executor
        self._run(State.MISSION, executor, first)

    def set_mission(self, items: list[MissionItem]) -> None:
        """Replace the stored mission (the upload protocol calls this only once it is complete)."""
        if self.state == State.MISSION:
            raise Refused("mission upload refused while the mission is running")
        self.mission = list(items)
        self.mission_executor = None

    def set_param(self, name: str, value: float) -> float:
        """Set a parameter in flight; the cascade reads it at the next control step.

        A law switch (POS/ALT/ATT_CTRL) keeps each axis's integral and restarts MASMC's K_a at its
        threshold K_m, so the new law starts from the same integral state (no reset transient).
        """
        value = self.params.set(name, value)
        if name.endswith("_CTRL"):
            from .control.laws import CS_BLOCK, CS_KA
            from .params import AXIS_BLOCK, SMC_EPS
            for axis in range(cascade.N_AXES):
                self.cs[axis * CS_BLOCK + CS_KA] = self.params.values[axis * AXIS_BLOCK + SMC_EPS]
        return value

    # ---- the control step -----------------------------------------------------------------------
    def update(self, t_us: int, measurement: np.ndarray) -> np.ndarray:
        """Motor commands (0 stopped, else 10..500) for the measurement at sim time t_us."""
        self.time_us = t_us
        self.measurement = measurement
        state = self.state
        if state == State.DISARMED:
            self.motor_cmd = np.zeros(4)
            return self.motor_cmd
        if state == State.ARMED:
            self._idle_on_ground(measurement)
            if self.disarm_at_us is not None and t_us >= self.disarm_at_us:
                self.disarm_at_us = None
                self.disarm()
                self.motor_cmd = np.zeros(4)
            return self.motor_cmd
        if self.executor is not None:
            self._advance_executor(t_us, measurement)
            if self.state == State.ARMED:
                return self.motor_cmd
        dt = self.control_dt_us * 1e-6
        self.motor_cmd = cascade.cascade_update(measurement, self.reference, self.params.values, self.cs, dt,
                                                self.motor_cmd, self.diag)
        return self.motor_cmd

    # ---- internals ------------------------------------------------------------------------------
    def _advance_executor(self, t_us: int, m: np.ndarray) -> None:
        ex = self.executor
        before = len(ex.reached)
        seq_before = ex.current_seq
        ex.update(t_us, self.control_dt_us * 1e-6, m[0:3], self._on_ground(), self.reference, self.params)
        if self.state == State.MISSION:
            for seq in ex.reached[before:]:
                self.events.append(Event("reached", seq))
            if ex.current_seq != seq_before:
                self.events.append(Event("mission_current", ex.current_seq))
        for wc in ex.world_commands:
            self.events.append(Event("world", wc))
        ex.world_commands.clear()
        if ex.finished:
            self.executor = None
            if ex.landed_by_mission:
                self._touchdown()
            else:
                self._set_state(State.HOLD)

    def _touchdown(self) -> None:
        self._set_state(State.ARMED)
        self._idle_on_ground(self.measurement)
        delay = self.params.get("COM_DISARM_LND")
        self.disarm_at_us = self.time_us + int(delay * 1e6) if delay > 0 else None

    def _idle_on_ground(self, m: np.ndarray) -> None:
        self.reference[:] = (m[0], m[1], -m[2], m[8])
        cascade.reset(self.cs, self.params.values)
        self.motor_cmd = np.full(4, MOTOR_IDLE_CMD)

    def _run(self, state: State, executor: MissionExecutor, first: int = 0) -> None:
        if self.state == State.ARMED:
            cascade.reset(self.cs, self.params.values)
            m = self.measurement
            self.reference[:] = (m[0], m[1], -m[2], m[8])
        self.disarm_at_us = None
        executor.start(first)
        self.executor = executor
        self._set_state(state)
        if state == State.MISSION:
            self.events.append(Event("mission_current", executor.current_seq))

    def _require_armed(self) -> None:
        if self.state == State.DISARMED:
            raise Refused("refused: vehicle is disarmed")

    def _on_ground(self) -> bool:
        m = self.measurement
        return m is not None and -m[2] < ON_GROUND_ALT_M and abs(m[5]) < ON_GROUND_VZ_M_S

    def _set_state(self, state: State) -> None:
        if state != self.state:
            self.state = state
            self.events.append(Event("state", state))
            if state == State.DISARMED:
                self.motor_cmd = np.zeros(4)

    def drain_events(self) -> list[Event]:
        ev, self.events = self.events, []
        return ev


__all__ = ["FlightStack", "State", "Refused", "Event", "WorldCommand", "px4_custom_mode"]
