"""vio_ros: loosely coupled monocular visual-inertial odometry with metric scale."""

__version__ = "0.1.0"
