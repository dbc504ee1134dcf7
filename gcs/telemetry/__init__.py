"""Ground-side telemetry: capture the Zenoh bus to MCAP, check/recover files, replay them."""
