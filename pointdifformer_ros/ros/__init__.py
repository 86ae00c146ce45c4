"""ROS 2 adapter: the node, message conversions and bag playback (the only rclpy users)."""
