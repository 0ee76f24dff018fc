"""Monocular ORB visual odometry (no ROS; one helper thread for a keyframe's FAST corners)."""
