"""sitl.world.apply_world_command: USER_1 / USER_2 on a Vehicle, all of it or nothing."""
import math

import numpy as np
import pytest

from sitl.vehicle import ForceDisturbance, Vehicle
from sitl.vehicle_params import Perturbation
from sitl.world import apply_world_command
from spider_link.contract import MAV_CMD_USER_1, MAV_CMD_USER_2


def vehicle_at(time_us: int) -> Vehicle:
    v = Vehicle()
    v.step(np.zeros(4), time_us // v.physics_dt_us)
    return v


def test_force_starts_now_and_lasts_its_duration():
    v = vehicle_at(13_000)
    applied = apply_world_command(v, MAV_CMD_USER_1, (0.0, 0.1, 0.3, 1.5))
    assert v.disturbance == ForceDisturbance((0.0, 0.1, 0.3), 13_000, 1_500_000)
    assert applied == "force (0.0, 0.1, 0.3) N for 1.5 s"


def test_perturbation_takes_every_scale():
    v = Vehicle()
    applied = apply_world_command(v, MAV_CMD_USER_2, (1, 1.1, 1.3, 1.3))
    assert v.perturbation == Perturbation(1.0, 1.1, 1.3, 1.3)
    assert applied == f"perturbation {Perturbation(1.0, 1.1, 1.3, 1.3)}"


@pytest.mark.parametrize("command, params, field", [
    (MAV_CMD_USER_1, (0.0, 0.0, math.nan, 1.0), "fz"),
    (MAV_CMD_USER_1, (0.1, 0.0, 0.0, 601.0), "duration"),
    (MAV_CMD_USER_2, (1.3, 1.3, 1.3, 2.5), "torque"),        # the first three would do: none is applied
    (MAV_CMD_USER_2, (1.3, 1.3, 1.3), "4 parameters"),
    (400, (1, 0, 0, 0), "not a world command"),
])
def test_a_bad_command_changes_nothing(command, params, field):
    v = vehicle_at(5_000)
    apply_world_command(v, MAV_CMD_USER_1, (0.0, 0.0, 0.2, 0.0))
    apply_world_command(v, MAV_CMD_USER_2, (1.1, 1.0, 1.0, 1.0))
    before = (v.disturbance, v.perturbation, v._packed.copy(), v._force.copy())
    with pytest.raises(ValueError, match=field):
        apply_world_command(v, command, params)
    assert (v.disturbance, v.perturbation) == before[:2]
    assert np.array_equal(v._packed, before[2]) and np.array_equal(v._force, before[3])
