"""Odometry: the scan -> pose pipeline and its map refinement (no ROS)."""
