"""The ROS 2 layer: message conversions (and, later, the node). The only place rclpy lives."""
