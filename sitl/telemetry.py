"""The SITL's telemetry on the Zenoh bus (keys spider/<i>/sitl/<topic>, schemas in spider_bus.schemas).

sitl/state at the physics rate (every `decimation`-th physics step), sitl/sensors at the frame
rate, sitl/link once a second of sim time and on every stall. The high-rate topics are
spider_bus.samples Structs, published a control step's worth at a time.
"""
from __future__ import annotations

import math

import numpy as np

from spider_bus import samples
from spider_bus.publisher import TelemetryPublisher

from .vehicle import Vehicle


class SitlTelemetry:
    def __init__(self, instance: int, connect: str | None, decimation: int = 1):
        if decimation < 1:
            raise ValueError("state decimation must be >= 1")
        self.pub = TelemetryPublisher(instance, "sitl", connect)
        self.decimation = decimation
        self._step = 0
        self._next_link_us = 0
        self._last_p = None
        self._perturbation = None
        self._force = [0.0, 0.0, 0.0]

    def _perturbation_of(self, v: Vehicle) -> samples.Perturbation:
        p = v.perturbation
        if p is not self._last_p:
            self._last_p = p
            self._perturbation = samples.Perturbation(p.mass, p.inertia, p.thrust, p.torque)
        return self._perturbation

    def _state(self, t_us: int, s: list, pert, force) -> samples.State:
        return samples.State(t_us, 0, s[0:3], s[3:6], s[6:9], s[9:12], s[12:16], force, pert)

    def initial(self, v: Vehicle) -> None:
        self._force = v.applied_force_n().tolist()
        self.pub.publish_samples("state", [self._state(v.time_us, v.state.tolist(), self._perturbation_of(v),
                                                       self._force)])

    def after_step(self, t0_us: int, n_steps: int, v: Vehicle) -> None:
        """The states of the physics steps just integrated from t0_us."""
        dt = v.physics_dt_us
        force = self._force = v.applied_force_n().tolist()
        pert = self._perturbation_of(v)
        first = self.decimation - 1 - self._step % self.decimation      # the first substep that is due
        self._step += n_steps
        if first >= n_steps:
            return
        rows = v.substates[first:n_steps:self.decimation].tolist()
        state = self._state
        self.pub.publish_samples("state", [state(t0_us + (k + 1) * dt, r, pert, force)
                                           for k, r in zip(range(first, n_steps, self.decimation), rows)])

    def sensors(self, t_us: int, sensor: np.ndarray) -> None:
        """The sensor vector of a frame (sitl.sensors layout)."""
        s = sensor.tolist()
        sonar = s[8]
        self.pub.publish_samples("sensors", [samples.Sensors(t_us, 0, s[0:3], s[3:6], s[6], s[7],
                                                             None if math.isnan(sonar) else sonar)])

    def link(self, t_us: int, stats, waiting_s: float, force: bool = False) -> None:
        if force or t_us >= self._next_link_us:
            self._next_link_us = t_us + 1_000_000
            self.pub.publish("link", t_us, {"frames": stats.frames, "missed": stats.missed, "stalls": stats.stalls,
                                            "waiting_s": waiting_s})

    def close(self) -> None:
        self.pub.close()
