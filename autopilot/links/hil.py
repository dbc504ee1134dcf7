"""The autopilot side of the HIL link (see sitl/hil_server.py for the message contents).

It wakes the simulator with HEARTBEATs, turns each frame (HIL_SENSOR, optional DISTANCE_SENSOR,
then ODOMETRY, all stamped t_k) into a measurement, and answers it with HIL_ACTUATOR_CONTROLS
stamped t_k: the answer that drives the lockstep.
"""
from __future__ import annotations

import socket
import time

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from spider_link.fastlink import HIL_MESSAGES, FastLink, parse_datagram

from ..estimator import GroundTruthEstimator

_ODOMETRY = mavlink.MAVLINK_MSG_ID_ODOMETRY
_DISTANCE = mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR

MOTOR_CMD_FULL = 500.0
_ZEROS12 = [0.0] * 12


class HilClient:
    def __init__(self, sim_port: int, sysid: int, host: str = "127.0.0.1", log=print):
        self.sim_addr = (host, sim_port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, 0))
        self.sock.setblocking(False)
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=mavlink.MAV_COMP_ID_AUTOPILOT1)
        self.mav.robust_parsing = True
        # HIL_SENSOR is read by no estimator here (ground truth comes from ODOMETRY): skip its decoding
        self.fast = FastLink(sysid, mavlink.MAV_COMP_ID_AUTOPILOT1, HIL_MESSAGES,
                             ignore=(mavlink.MAVLink_hil_sensor_message,))
        self.estimator = GroundTruthEstimator()
        self.log = log
        self.last_wake = 0.0
        self.frames = 0
        self.bad_frames = 0
        self.sonar_m: float | None = None

    def wake(self) -> None:
        """HEARTBEAT to the simulator, as PX4 does, until frames flow (at most twice a second)."""
        now = time.monotonic()
        if now - self.last_wake >= 0.5:
            self.last_wake = now
            hb = self.mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0)
            self._sendto(hb.pack(self.mav))

    def _sendto(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.sim_addr)
        except OSError:
            pass      # the simulator is not up yet

    def receive(self) -> list[tuple[int, np.ndarray]]:
        """Frames that arrived: (t_us, measurement) for each ODOMETRY.

        Returns as soon as a datagram held a frame: in lockstep there is never a second one waiting,
        and not asking again saves a failing recvfrom per frame.
        """
        frames = []
        while not frames:
            try:
                data, addr = self.sock.recvfrom(65536)
            except (BlockingIOError, socket.timeout):
                return frames
            except OSError:
                return frames
            known, rest = self.fast.unpack(data)
            for msg_id, _, _, msg in known:
                if msg_id == _ODOMETRY:
                    frames.append((int(msg.time_usec), self.estimator.on_odometry(msg)))
                    self.frames += 1
                elif msg_id == _DISTANCE:
                    self.sonar_m = msg.current_distance * 0.01
            if not rest:
                continue
            try:
                msgs, leftover = parse_datagram(self.mav, rest)
                if leftover:
                    self.bad_frames += 1
                    self.log(f"HIL frame cut short ({leftover} bytes, ignored)")
            except Exception as exc:
                self.bad_frames += 1
                self.log(f"unparsable HIL datagram: {exc}")
                continue
            for msg in msgs:
                kind = msg.get_type()
                if kind == "ODOMETRY":
                    frames.append((int(msg.time_usec), self.estimator.on_odometry(msg)))
                    self.frames += 1
                elif kind == "DISTANCE_SENSOR":
                    self.sonar_m = msg.current_distance * 0.01
                elif kind == "COMMAND_ACK" and msg.result != mavlink.MAV_RESULT_ACCEPTED:
                    # the autopilot validated it first, so a refusal here means the two disagree: say so
                    self.log(f"the simulator refused world command {msg.command} (result {msg.result})")
                elif kind == "BAD_DATA":
                    self.bad_frames += 1
        return frames

    def spin(self, duration_s: float) -> list[tuple[int, np.ndarray]]:
        """Busy-poll for a frame for up to duration_s (the socket is non-blocking)."""
        end = time.perf_counter() + duration_s
        while time.perf_counter() < end:
            frames = self.receive()
            if frames:
                return frames
        return []

    def send_actuators(self, t_us: int, motor_cmd: np.ndarray) -> None:
        c = motor_cmd.tolist()
        controls = [c[0] / MOTOR_CMD_FULL, c[1] / MOTOR_CMD_FULL, c[2] / MOTOR_CMD_FULL, c[3] / MOTOR_CMD_FULL] + _ZEROS12
        armed = mavlink.MAV_MODE_FLAG_SAFETY_ARMED if c[0] or c[1] or c[2] or c[3] else 0
        self._sendto(self.fast.pack(mavlink.MAVLink_hil_actuator_controls_message, t_us, controls, armed, 0))

    def send_world_command(self, command: int, params: tuple[float, ...]) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self._sendto(self.mav.command_long_encode(1, 0, command, 0, *p[:7]).pack(self.mav))

    def close(self) -> None:
        self.sock.close()
