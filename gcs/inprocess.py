"""In-process runner: the SITL's Vehicle and the autopilot's FlightStack composed without sockets.

Same physics (`sitl.vehicle.Vehicle.step`) and the same flight stack
(`autopilot.commander.FlightStack.update`) as the two processes, stepped in the same order as the
lockstep HIL link: the frame for t_k is handed to the autopilot, its world commands (USER_1/2) are
applied, then the plant integrates [t_k, t_k+1) with the motor commands it returned.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from autopilot import cascade
from autopilot.commander import FlightStack, State
from autopilot.control.laws import CS_BLOCK, CS_KA, CS_S
from autopilot.mission_item import MissionItem
from autopilot.params import ParamStore
from sitl.vehicle import Vehicle
from sitl.vehicle_params import Perturbation
from sitl.world import apply_world_command

from .experiments import Experiment, Samples, controller_params


@dataclass
class FlightRecord:
    """Control-rate record of one flight; time in s after mission start."""

    t_s: np.ndarray
    state: np.ndarray        # (n, 12): NED pos, NED vel, Euler, body rates
    reference: np.ndarray    # (n, 4): north, east, altitude, yaw
    u: np.ndarray            # (n, 4): u1 [N], u2..u4 [N m]
    motor_cmd: np.ndarray    # (n, 4)
    att_ref: np.ndarray      # (n, 2): roll, pitch references
    k_a: np.ndarray          # (n, 6): switching gain per axis (X, Y, Z, ROLL, PITCH, YAW)
    s: np.ndarray            # (n, 6): sliding surface per axis
    mission_seq: np.ndarray  # (n,)
    completed: bool

    def samples(self) -> Samples:
        st, ref = self.state, self.reference
        return Samples(self.t_s, st[:, 0], st[:, 1], -st[:, 2], ref[:, 0], ref[:, 1], ref[:, 2])


def fly(mission: list[MissionItem], params: ParamStore, perturbation: Perturbation = Perturbation(),
        max_duration_s: float = 200.0, control_dt_us: int = 5000, physics_dt_us: int = 1000) -> FlightRecord:
    """Arm on the ground, fly the mission to the end (landed and disarmed) or max_duration_s."""
    if control_dt_us % physics_dt_us:
        raise ValueError("the control period must be a multiple of the physics step")
    n_sub = control_dt_us // physics_dt_us
    vehicle = Vehicle(perturbation=perturbation, physics_dt_us=physics_dt_us)
    stack = FlightStack(params, control_dt_us)
    stack.update(0, vehicle.state[:12].copy())
    stack.set_mission(mission)
    stack.arm()
    stack.start_mission()
    n_max = int(max_duration_s * 1e6 / control_dt_us) + 1
    t = np.empty(n_max)
    rec_state = np.empty((n_max, 12))
    rec_ref = np.empty((n_max, 4))
    rec_diag = np.empty((n_max, cascade.N_DIAG))
    rec_cmd = np.empty((n_max, 4))
    rec_cs = np.empty((n_max, cascade.N_CS))
    cs_flat = stack.cs.reshape(cascade.N_CS)    # a view (the stack updates cs in place): 1-D copies are cheaper
    rec_seq = np.empty(n_max, dtype=np.int32)
    completed = False
    executor = stack.mission_executor
    n = 0
    for k in range(n_max):
        t_us = k * control_dt_us
        meas = vehicle.state[:12].copy()
        cmd = stack.update(t_us, meas)
        if stack.events:
            for ev in stack.drain_events():
                if ev.kind == "world":
                    apply_world_command(vehicle, ev.value.command, ev.value.params)
        t[k] = t_us * 1e-6
        rec_state[k] = meas
        rec_ref[k] = stack.reference
        rec_diag[k] = stack.diag
        rec_cmd[k] = cmd
        rec_cs[k] = cs_flat                   # whole controller state; K_a and s are sliced out below
        rec_seq[k] = executor.current_seq
        n = k + 1
        if stack.state == State.DISARMED:
            completed = stack.mission_executor is not None and stack.mission_executor.finished
            break
        vehicle.step(cmd, n_sub)
    cs_rec = rec_cs[:n].reshape(n, cascade.N_AXES, CS_BLOCK)
    return FlightRecord(t[:n], rec_state[:n], rec_ref[:n], rec_diag[:n, cascade.D_U1:cascade.D_U4 + 1], rec_cmd[:n],
                        rec_diag[:n, cascade.D_PHI_REF:cascade.D_THETA_REF + 1], cs_rec[:, :, CS_KA].copy(),
                        cs_rec[:, :, CS_S].copy(), rec_seq[:n], completed)


def experiment_params(exp: Experiment, controller: str, variant: str) -> ParamStore:
    params = ParamStore()
    params.set_many({**exp.params, **exp.variants[variant], **controller_params(controller)})
    return params


def fly_experiment(exp: Experiment, controller: str, variant: str) -> FlightRecord:
    return fly(exp.mission, experiment_params(exp, controller, variant), exp.perturbation, exp.max_duration_s)
