"""Monocular ORB visual odometry (no ROS; two helper threads for OpenCV calls, same results)."""
