"""Parameter files in MAVProxy's `param save` format, read by the autopilot (--params) and the
ground side (`spider-gcs param load`). Plain Python: importing it costs nothing."""
from __future__ import annotations


def load_param_file(path: str) -> dict[str, float]:
    """MAVProxy `param save` format: 'NAME VALUE' per line, '#' comments."""
    values = {}
    with open(path) as f:
        for n, line in enumerate(f, 1):
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            parts = line.replace(",", " ").split()
            if len(parts) < 2:
                raise ValueError(f"{path}:{n}: expected 'NAME VALUE'")
            try:
                values[parts[0]] = float(parts[1])
            except ValueError:
                raise ValueError(f"{path}:{n}: value {parts[1]!r} is not a number") from None
    return values
