"""The cascade of the paper's Fig. 3: x-y position -> (roll, pitch) references, altitude -> u1,
attitude -> u2, u3, u4, then the mixer. Compiled; the same function runs in the autopilot process
and in the in-process runner.

Measurement m (float64[12], from the estimator): NED position [m], NED velocity [m/s],
Euler angles (phi, theta, psi) [rad], body rates (p, q, r) [rad/s].
Reference r (float64[4]): north [m], east [m], altitude h = -down [m], yaw [rad]; references are
piecewise constant (waypoint steps), so their rates and accelerations are zero.

Model inversion of each loop's acceleration command a (nominal model from the parameter table):
- altitude (eq. 28, 59): h_ddot = -z_ddot = u1 cphi cth / m - g  =>  u1 = m (g + a_h) / (cphi cth)
- roll  (eq. 29, 50): u2 = Ixx a_phi - (Iyy - Izz) q r + J_r Omega_r q
- pitch (eq. 30, 53): u3 = Iyy a_th  - (Izz - Ixx) p r - J_r Omega_r p     (p r coupling, eq. 53's
  K_z_theta read as K_d_theta, the gyroscopic term with the physical sign of eqs. 16-17)
- yaw   (eq. 31, 56): u4 = Izz a_psi - (Ixx - Iyy) p q
  The paper's form uses body rates as Euler-angle rates (near hover); so do we.
- Anti-windup: the altitude axis is marked saturated when u1 reaches THR_MAX_N (or 0), the x-y
  axes when a tilt reference is clipped; the laws then hold their integrators (see laws.py).
- x-y: with the yaw-rotated acceleration command (a_f forward, a_r right), eqs. 26-27 near hover
  give theta_ref = -atan(a_f / g), phi_ref = atan(a_r cos(theta_ref) / g), both clipped to
  POS_TILT_MAX. Omega_r is estimated from the previous motor commands.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from .control.laws import CS_BLOCK, CS_SAT, axis_update, reset_axis
from .mixer import MOTOR_CMD_TO_W2, mix
from .params import (
    AXIS_BLOCK, AXIS_PITCH, AXIS_ROLL, AXIS_X, AXIS_Y, AXIS_YAW, AXIS_Z, P, axis_base,
)

N_AXES = 6
N_CS = N_AXES * CS_BLOCK
# Diagnostics written by cascade_update: u1..u4, roll and pitch references.
D_U1, D_U2, D_U3, D_U4, D_PHI_REF, D_THETA_REF = range(6)
N_DIAG = 6

_BASE_X = axis_base(AXIS_X)
_BASE_Y = axis_base(AXIS_Y)
_BASE_Z = axis_base(AXIS_Z)
_BASE_ROLL = axis_base(AXIS_ROLL)
_BASE_PITCH = axis_base(AXIS_PITCH)
_BASE_YAW = axis_base(AXIS_YAW)


@njit(cache=True)
def reset(cs: np.ndarray, g: np.ndarray) -> None:
    for axis in range(N_AXES):
        reset_axis(cs, axis * CS_BLOCK, g, axis * AXIS_BLOCK)


def new_state(g: np.ndarray) -> np.ndarray:
    cs = np.zeros(N_CS)
    reset(cs, g)
    return cs


@njit(cache=True)
def _sign(v: float) -> float:
    return 1.0 if v > 0.0 else (-1.0 if v < 0.0 else 0.0)


@njit(cache=True)
def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


@njit(cache=True)
def cascade_update(m: np.ndarray, r: np.ndarray, g: np.ndarray, cs: np.ndarray, dt: float,
                   last_cmd: np.ndarray, diag: np.ndarray) -> np.ndarray:
    """One control step: motor commands (10..500) for measurement m and reference r."""
    pos_law = int(g[P.POS_CTRL])
    alt_law = int(g[P.ALT_CTRL])
    att_law = int(g[P.ATT_CTRL])
    grav = 9.81
    mass = g[P.MDL_MASS]
    ixx = g[P.MDL_IXX]
    iyy = g[P.MDL_IYY]
    izz = g[P.MDL_IZZ]
    phi, theta, psi = m[6], m[7], m[8]
    p, q, rr = m[9], m[10], m[11]

    # x-y position loop -> attitude references.
    a_n = axis_update(pos_law, r[0] - m[0], -m[3], 0.0, dt, g, _BASE_X, cs, AXIS_X * CS_BLOCK)
    a_e = axis_update(pos_law, r[1] - m[1], -m[4], 0.0, dt, g, _BASE_Y, cs, AXIS_Y * CS_BLOCK)
    cpsi = math.cos(psi)
    spsi = math.sin(psi)
    a_f = cpsi * a_n + spsi * a_e
    a_r = -spsi * a_n + cpsi * a_e
    tilt = g[P.POS_TILT_MAX]
    theta_raw = -math.atan(a_f / grav)
    theta_ref = min(max(theta_raw, -tilt), tilt)
    phi_raw = math.atan(a_r * math.cos(theta_ref) / grav)
    phi_ref = min(max(phi_raw, -tilt), tilt)
    tilt_saturated = theta_raw != theta_ref or phi_raw != phi_ref
    cs[AXIS_X * CS_BLOCK + CS_SAT] = _sign(a_n) if tilt_saturated else 0.0
    cs[AXIS_Y * CS_BLOCK + CS_SAT] = _sign(a_e) if tilt_saturated else 0.0

    # Altitude loop -> u1 (eq. 59 in h = -z).
    a_h = axis_update(alt_law, r[2] + m[2], m[5], 0.0, dt, g, _BASE_Z, cs, AXIS_Z * CS_BLOCK)
    tilt_factor = max(math.cos(phi) * math.cos(theta), 0.5)
    u1 = mass * (grav + a_h) / tilt_factor
    thrust_max = g[P.THR_MAX_N]
    cs[AXIS_Z * CS_BLOCK + CS_SAT] = 1.0 if u1 >= thrust_max else (-1.0 if u1 <= 0.0 else 0.0)

    # Attitude loops -> u2, u3, u4 (eqs. 50, 53, 56).
    w = np.sqrt(MOTOR_CMD_TO_W2 * last_cmd)
    h_rotor = g[P.MDL_JR] * (w[0] - w[1] + w[2] - w[3])
    a_phi = axis_update(att_law, phi_ref - phi, -p, 0.0, dt, g, _BASE_ROLL, cs, AXIS_ROLL * CS_BLOCK)
    a_th = axis_update(att_law, theta_ref - theta, -q, 0.0, dt, g, _BASE_PITCH, cs, AXIS_PITCH * CS_BLOCK)
    a_psi = axis_update(att_law, _wrap(r[3] - psi), -rr, 0.0, dt, g, _BASE_YAW, cs, AXIS_YAW * CS_BLOCK)
    u = np.empty(4)
    u[0] = u1
    u[1] = ixx * a_phi - (iyy - izz) * q * rr + h_rotor * q
    u[2] = iyy * a_th - (izz - ixx) * p * rr - h_rotor * p
    u[3] = izz * a_psi - (ixx - iyy) * p * q
    diag[D_U1] = u[0]
    diag[D_U2] = u[1]
    diag[D_U3] = u[2]
    diag[D_U4] = u[3]
    diag[D_PHI_REF] = phi_ref
    diag[D_THETA_REF] = theta_ref
    return mix(u, g[P.MDL_KT], g[P.MDL_KQ], g[P.MDL_ARM], thrust_max)
