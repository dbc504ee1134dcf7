"""The SITL's telemetry on the Zenoh bus (keys spider/<i>/sitl/<topic>, schemas in spider_bus.schemas).

sitl/state at the physics rate (every `decimation`-th physics step), sitl/sensors at the frame
rate, sitl/link once a second of sim time and on every stall.
"""
from __future__ import annotations

from spider_bus.publisher import TelemetryPublisher

from .sensors import SensorFrame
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
        self._p_dict: dict = {}
        self._force = [0.0, 0.0, 0.0]

    def _state(self, t_us: int, x, v: Vehicle) -> None:
        p = v.perturbation
        s = x.tolist()                 # one conversion, then list slices (hot: 1 kHz)
        self.pub.publish("state", t_us, {
            "pos_ned_m": s[0:3], "vel_ned_m_s": s[3:6], "euler_rad": s[6:9], "rates_rad_s": s[9:12],
            "rotor_rad_s": s[12:16], "force_n": self._force, "perturbation": self._perturbation(p),
        })

    def _perturbation(self, p) -> dict:
        if p is not self._last_p:
            self._last_p = p
            self._p_dict = {"mass": p.mass, "inertia": p.inertia, "thrust": p.thrust, "torque": p.torque}
        return self._p_dict

    def initial(self, v: Vehicle) -> None:
        self._force = v.applied_force_n().tolist()
        self._state(v.time_us, v.state, v)

    def after_step(self, t0_us: int, n_steps: int, v: Vehicle) -> None:
        """The states of the physics steps just integrated from t0_us."""
        dt = v.physics_dt_us
        self._force = v.applied_force_n().tolist()
        for k in range(n_steps):
            self._step += 1
            if self._step % self.decimation == 0:
                self._state(t0_us + (k + 1) * dt, v.substates[k], v)

    def sensors(self, t_us: int, s: SensorFrame) -> None:
        self.pub.publish("sensors", t_us, {
            "gyro_rad_s": list(s.gyro_rad_s), "accel_m_s2": list(s.accel_m_s2), "pressure_hpa": s.pressure_hpa,
            "baro_alt_m": s.baro_alt_m, "sonar_m": s.sonar_m,
        })

    def link(self, t_us: int, stats, waiting_s: float, force: bool = False) -> None:
        if force or t_us >= self._next_link_us:
            self._next_link_us = t_us + 1_000_000
            self.pub.publish("link", t_us, {"frames": stats.frames, "missed": stats.missed, "stalls": stats.stalls,
                                            "waiting_s": waiting_s})

    def close(self) -> None:
        self.pub.close()
