"""Wire-level helpers shared by the SITL and the autopilot (they meet only on the wire)."""
