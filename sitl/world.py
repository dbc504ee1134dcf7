"""Commands for the vehicle's world (DESIGN.md "Vehicle-side commands"): MAV_CMD_USER_1 sets the
external force, MAV_CMD_USER_2 the process perturbation.

`apply_world_command` is the one place they act on a `Vehicle`: the SITL process calls it for
each COMMAND_LONG on the HIL link, the in-process runner for each world command of the mission.
"""
from __future__ import annotations

from spider_link.contract import MAV_CMD_USER_1, validate_world_command

from .vehicle import ForceDisturbance, Vehicle
from .vehicle_params import Perturbation


def apply_world_command(vehicle: Vehicle, command: int, params) -> str:
    """Apply USER_1 / USER_2 with `params` (param1..4) from the vehicle's current time; returns what
    was applied, in one line. ValueError (naming the field) if the command or a parameter is not
    valid: then nothing is applied."""
    p = validate_world_command(command, params)
    if command == MAV_CMD_USER_1:
        disturbance = ForceDisturbance.from_command(*p, start_us=vehicle.time_us)
        vehicle.set_disturbance(disturbance)
        return f"force {disturbance.force_n} N for {p[3]} s"
    perturbation = Perturbation(*p)
    vehicle.set_perturbation(perturbation)
    return f"perturbation {perturbation}"
