"""vio_ros core: numpy/scipy/OpenCV only; never imports rclpy or message types."""
