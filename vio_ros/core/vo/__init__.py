"""Monocular ORB visual odometry (no ROS, no threads)."""
