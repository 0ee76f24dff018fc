"""Console scripts (thin argparse front ends over vio_ros.core)."""
