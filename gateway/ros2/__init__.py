"""The ROS 2 bridge process: ROS 2 robots on rmw_zenoh as fieldgw UGVs (docs/ros2.md)."""
