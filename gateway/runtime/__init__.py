"""The running gateway process: transports, the planner worker, views, supervision."""
