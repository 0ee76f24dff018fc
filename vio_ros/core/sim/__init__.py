"""Simulation: trajectories, IMU synthesis, simulated VO (no ROS)."""
