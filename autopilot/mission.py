"""Mission executor: turns the mission items into a position/altitude reference, one item at a time.

Semantics (local NED, references are steps, as in the paper's experiments):
- NAV_TAKEOFF z: reference steps to altitude -z above the current x, y; done when the altitude
  error is below MIS_TKO_ACC.
- NAV_WAYPOINT x y z, param1 hold [s], param2 acceptance radius [m] (0 = MIS_ACC_RAD): reference
  steps to the point; reached when the 3-D distance is inside the radius; done after the hold time
  counted from the moment it was reached. (An acceptance radius larger than the step starts the
  hold when the item becomes current: the paper's "a waypoint every 15 s".)
- NAV_LOITER_TIME param1 [s] x y z (NaN = stay at the current reference): as a waypoint with the
  default radius and param1 as the hold.
- NAV_LAND x y (NaN = here): the altitude reference descends at MIS_LAND_SPD; done on touchdown.
- USER_1 / USER_2: handed to the vehicle's world (a `WorldCommand`), done at once.
Items complete in order; each completion is reported (MISSION_ITEM_REACHED). Times are sim time.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from spider_link.contract import WORLD_COMMANDS

from .mission_item import NAV_LAND, NAV_LOITER_TIME, NAV_TAKEOFF, NAV_WAYPOINT, MissionItem

LAND_REF_FLOOR_M = -0.3        # the landing reference keeps descending to this, below ground


@dataclass(frozen=True)
class WorldCommand:
    """A command for the vehicle's world (USER_1 force, USER_2 perturbation), forwarded to the SITL."""

    command: int
    params: tuple[float, ...]


@dataclass
class ItemProgress:
    index: int
    started_us: int | None = None      # set by the first update that runs the item
    reached_us: int | None = None


@dataclass
class MissionExecutor:
    items: list[MissionItem]
    progress: ItemProgress | None = None
    reached: list[int] = field(default_factory=list)      # seqs completed, in order
    world_commands: list[WorldCommand] = field(default_factory=list)
    finished: bool = False
    landed_by_mission: bool = False

    def start(self, index: int = 0) -> None:
        """Make item `index` current; it starts at the next update (the next control step)."""
        self.progress = ItemProgress(index) if index < len(self.items) else None
        self.finished = self.progress is None

    @property
    def current_seq(self) -> int:
        return self.progress.index if self.progress else len(self.items)

    def current_item(self) -> MissionItem | None:
        return self.items[self.progress.index] if self.progress else None

    def update(self, t_us: int, dt_s: float, pos_ned: np.ndarray, on_ground: bool, ref: np.ndarray,
               params) -> None:
        """Advance the mission; writes the reference (north, east, altitude, yaw) into ref in place.

        Instant items (USER_1/2) and items that complete chain within one step.
        """
        for _ in range(len(self.items) + 1):
            if self.progress is None:
                return
            item = self.items[self.progress.index]
            if self.progress.started_us is None:
                self.progress.started_us = t_us
            if not self._step_item(item, t_us, dt_s, pos_ned, on_ground, ref, params):
                return
            self.reached.append(item.seq)
            nxt = self.progress.index + 1
            if nxt < len(self.items):
                self.progress = ItemProgress(nxt, t_us)   # chained items start in this same step
            else:
                self.progress = None
                self.finished = True

    def _step_item(self, item: MissionItem, t_us: int, dt_s: float, pos: np.ndarray, on_ground: bool,
                   ref: np.ndarray, params) -> bool:
        cmd = item.command
        prog = self.progress
        altitude = -pos[2]
        if cmd in WORLD_COMMANDS:
            self.world_commands.append(WorldCommand(cmd, (item.param1, item.param2, item.param3, item.param4)))
            return True
        if cmd == NAV_TAKEOFF:
            if prog.started_us == t_us and prog.reached_us is None:
                ref[0], ref[1] = pos[0], pos[1]
            ref[2] = -item.z
            return abs(ref[2] - altitude) < params.get("MIS_TKO_ACC")
        if cmd == NAV_LAND:
            if not math.isnan(item.x):
                ref[0] = item.x
            if not math.isnan(item.y):
                ref[1] = item.y
            if prog.reached_us is None:
                prog.reached_us = t_us
                ref[2] = min(ref[2], altitude)
            ref[2] = max(ref[2] - params.get("MIS_LAND_SPD") * dt_s, LAND_REF_FLOOR_M)
            if on_ground and t_us > prog.started_us:
                self.landed_by_mission = True
                return True
            return False
        if cmd in (NAV_WAYPOINT, NAV_LOITER_TIME):
            if prog.reached_us is not None:            # holding: the reference is already in place
                return (t_us - prog.reached_us) >= int(round(item.param1 * 1e6))
            x = ref[0] if math.isnan(item.x) else item.x
            y = ref[1] if math.isnan(item.y) else item.y
            h = ref[2] if math.isnan(item.z) else -item.z
            ref[0], ref[1], ref[2] = x, y, h
            radius = item.param2 if cmd == NAV_WAYPOINT and item.param2 > 0 else params.get("MIS_ACC_RAD")
            dist = math.sqrt((x - pos[0]) ** 2 + (y - pos[1]) ** 2 + (h - altitude) ** 2)
            if dist > radius:
                return False
            prog.reached_us = t_us
            return int(round(item.param1 * 1e6)) <= 0
        raise ValueError(f"mission item {item.seq}: unsupported command {cmd}")
