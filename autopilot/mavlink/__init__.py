"""The autopilot's MAVLink links: to ground stations (ground_link.GroundLink and its protocols) and to the
simulator (hil_client.HilClient)."""
