"""Readers and writers of the standard formats (no ROS)."""
