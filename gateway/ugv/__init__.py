"""UGV-side tools: the MAVLink rover bridge that turns Zenoh waypoints into autopilot commands."""
