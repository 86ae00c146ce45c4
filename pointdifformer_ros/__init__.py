"""PointDifformer LiDAR odometry: core pipeline (numpy/torch), datasets, simulator, tools, ROS 2 node."""

__version__ = "0.1.0"
