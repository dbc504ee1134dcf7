"""Fly a paper experiment through the real lockstep stack and evaluate it from its capture.

A fresh SITL + autopilot per flight (the vehicle starts at rest at the origin, as in-process),
the experiment's parameters set over MAVLink (PARAM_SET), its perturbation sent as MAV_CMD_USER_2
before arming, the mission uploaded with the mission protocol (disturbances are USER_1 items in
it), everything captured from Zenoh to MCAP, and the record rebuilt from that capture.
"""
from __future__ import annotations

from pathlib import Path

from autopilot.mission_item import USER_2
from sitl.vehicle_params import Perturbation

from .experiments import Experiment
from .fly import fly_mission
from .inprocess import FlightRecord, experiment_params
from .launcher import Stack, StackConfig, ports
from .telemetry.capture import Capture
from .telemetry.report import record_from_capture
from .vehicle_client import VehicleClient


def fly_experiment_stack(exp: Experiment, controller: str, variant: str, instance: int, log_dir: Path,
                         timeout_s: float = 300.0) -> tuple[FlightRecord, Path, dict]:
    """Returns (record from the capture, capture path, completeness report)."""
    log_dir.mkdir(parents=True, exist_ok=True)
    path = log_dir / f"{exp.name}-{variant}-{controller}.mcap"
    capture: list[Capture] = []

    def on_bus(endpoint):
        capture.append(Capture(path, keys=f"spider/{instance}/**", connect=endpoint))

    wanted = experiment_params(exp, controller, variant).as_dict()
    stack = Stack(StackConfig(instance=instance, controller=controller), on_bus=on_bus)
    report = None
    try:
        stack.start()
        client = VehicleClient(f"udpin:127.0.0.1:{ports(instance)['api']}")
        try:
            overrides = {**exp.params, **exp.variants[variant]}
            for name in overrides:
                client.param_set(name, wanted[name])
            world = []
            if exp.perturbation != Perturbation():
                p = exp.perturbation
                world.append((USER_2, (p.mass, p.inertia, p.thrust, p.torque)))
            fly_mission(client, exp.mission, world_commands=world, timeout_s=timeout_s)
        finally:
            client.close()
    finally:
        stack.stop()
        if capture:
            capture[0].wait_idle(idle_s=0.3, timeout_s=10.0)
            report = capture[0].finish()
        stack.close_bus()
    return record_from_capture(path), path, report
