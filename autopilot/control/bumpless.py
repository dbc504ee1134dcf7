r"""Bumpless transfer: the integrator value with which a law continues from a given command.

When an axis's law, or a gain of its law, changes in flight (FlightStack.set_param), the axis's
integrator I is re-initialised so that the new law, evaluated at the axis's last error e and error
rate e_dot (laws.axis_update, zero reference acceleration), returns the command a it gave last:

    PID:        a = KP e + KI I + KD e_dot                       =>  I = (a - KP e - KD e_dot) / KI
    SMC, MASMC: a = (KP e_dot + KI i_dot + k sw(s) + ETA s) / KD,  s = KP e + KI I + KD e_dot  (eqs. 44-46)
                =>  s solves  k sw(s) + ETA s = KD a - KP e_dot - KI i_dot,  I = (s - KP e - KD e_dot) / KI

with k = EPS (SMC) or K_a (MASMC) and i_dot as the law has it (e inside the integration band and
not winding into a saturation, else 0). The integrator stays clamped to +-ILIM; a law with KI = 0
has no integrator to set. Plain Python: it runs only when a parameter changes.
"""
from __future__ import annotations

import math

import numpy as np

from ..params import (
    AXIS_BLOCK, LAW_MASMC, LAW_PID, PID_ILIM, PID_KD, PID_KI, PID_KP, SMC_EPS, SMC_ETA, SMC_IBAND, SMC_ILIM, SMC_KD, SMC_KI,
    SMC_KP, SMC_PHI,
)
from .laws import CS_E, CS_EDOT, CS_INT, CS_KA, CS_SAT


def solve_surface(rhs: float, k: float, eta: float, phi: float) -> float:
    r"""The sliding variable s with  k sw(s) + eta s = rhs  (the reaching law of eq. 46 solved for s).

    .. math::
        sw(s) = \mathrm{sat}(s / \phi)\ (\phi > 0), \qquad sw(s) = \mathrm{sgn}(s)\ (\phi = 0)

    The left side grows with s, so the solution is unique where it exists:
    phi > 0: s = rhs / (k/phi + eta) inside the layer (|rhs| <= k + eta phi), else
    s = (rhs - k sgn(rhs)) / eta; phi = 0: s = (rhs - k sgn(rhs)) / eta for |rhs| > k.
    Where none exists (|rhs| <= k with sgn, where the left side jumps from -k over 0 to k; or
    eta = 0 outside the layer), the nearest s: 0, or the layer's edge sgn(rhs) phi.

    Parameters
    ----------
    rhs : float
        Right side, KD a - KP e_dot - KI i_dot (in the unit of s).
    k : float
        Switching gain (EPS or K_a), >= 0.
    eta : float
        Linear reaching gain ETA, >= 0.
    phi : float
        Boundary-layer width PHI, >= 0 (0: sgn).

    Returns
    -------
    s : float
    """
    if phi > 0.0:
        slope = k / phi + eta
        if slope > 0.0 and abs(rhs) <= slope * phi:
            return rhs / slope
        if eta > 0.0:
            return (rhs - math.copysign(k, rhs)) / eta
        return math.copysign(phi, rhs)
    if abs(rhs) <= k or eta <= 0.0:
        return 0.0
    return (rhs - math.copysign(k, rhs)) / eta


def bumpless_integrator(law: int, g: np.ndarray, axis: int, cs: np.ndarray, a: float) -> float:
    """The integrator value with which `law` gives the command a at the axis's last error and error rate.

    Formulas in the module docstring; the laws are laws.axis_update's.

    Parameters
    ----------
    law : int
        LAW_PID, LAW_SMC or LAW_MASMC (the new law).
    g : np.ndarray
        Packed parameter vector, with the new gains.
    axis : int
        AXIS_X .. AXIS_YAW.
    cs : np.ndarray
        Controller state; of row `axis` it reads the last error CS_E, error rate CS_EDOT, saturation
        flag CS_SAT, K_a CS_KA (MASMC) and the present integrator CS_INT. Not modified.
    a : float
        The command to continue from [m/s^2 or rad/s^2].

    Returns
    -------
    float
        The integrator, clamped to +-ILIM; the present cs[axis, CS_INT] when the law has no integrator (KI <= 0).
    """
    gb = axis * AXIS_BLOCK
    e, e_dot = cs[axis, CS_E], cs[axis, CS_EDOT]
    if law == LAW_PID:
        ki, lim = g[gb + PID_KI], g[gb + PID_ILIM]
        if ki <= 0.0:
            return cs[axis, CS_INT]
        integral = (a - g[gb + PID_KP] * e - g[gb + PID_KD] * e_dot) / ki
    else:
        kp, ki, kd = g[gb + SMC_KP], g[gb + SMC_KI], g[gb + SMC_KD]
        lim = g[gb + SMC_ILIM]
        if ki <= 0.0:
            return cs[axis, CS_INT]
        winding = cs[axis, CS_SAT] * e > 0.0
        i_dot = e if (abs(e) < g[gb + SMC_IBAND] and not winding) else 0.0
        k_sw = cs[axis, CS_KA] if law == LAW_MASMC else g[gb + SMC_EPS]
        s = solve_surface(kd * a - kp * e_dot - ki * i_dot, k_sw, g[gb + SMC_ETA], g[gb + SMC_PHI])
        integral = (s - kp * e - kd * e_dot) / ki
    return min(max(integral, -lim), lim)
