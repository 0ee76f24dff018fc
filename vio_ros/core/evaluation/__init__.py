"""Evaluation: trajectory alignment, ATE, scale metrics, sweeps and plots (no ROS)."""
