"""Recording and reading logs: MCAP files of bus topics (JSON with JSON schemas) and ROS1/ROS2 bags."""
