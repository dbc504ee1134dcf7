"""Parameter files checked on the ground before anything is sent: `spider-gcs param load`, and the
`--params` of the commands that start a stack.

The format is MAVProxy's `param save` (autopilot.param_file reads it); every value is then checked
against the autopilot's one parameter table (autopilot.params: known name, finite, within its
range, an integer where the type is one), so a file is applied all or nothing.
"""
from __future__ import annotations

from autopilot.param_file import load_param_file
from autopilot.params import ParamError, ParamStore


def check_param(name: str, value: float) -> None:
    """ValueError (naming the parameter and the rule) unless the vehicle's table would take `value` for `name`."""
    try:
        ParamStore().set(name, value)
    except ParamError as exc:
        raise ValueError(str(exc)) from None


def load_checked_params(path: str) -> dict[str, float]:
    """The NAME -> value lines of a parameter file, every one checked; ValueError 'FILE:LINE: what' at the
    first bad line (OSError if unreadable)."""
    values = load_param_file(path)                 # the syntax: 'FILE:LINE: ...'
    lines = _first_lines(path)
    store = ParamStore()
    for name, value in values.items():
        try:
            store.set(name, value)
        except ParamError as exc:
            raise ValueError(f"{path}:{lines.get(name, '?')}: {exc}") from None
    return values


def _first_lines(path: str) -> dict[str, int]:
    """The line each parameter name is on (as load_param_file splits lines: '#' comments, commas)."""
    out: dict[str, int] = {}
    with open(path) as f:
        for n, line in enumerate(f, 1):
            parts = line.split("#", 1)[0].replace(",", " ").split()
            if parts:
                out[parts[0]] = n          # load_param_file keeps the last value of a name: so do we
    return out
