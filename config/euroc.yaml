# vio_ros options for the EuRoC MAV (ADIS16448 IMU, VI-Sensor cam0 752x480 at 20 Hz).
# Only what differs from the defaults (vio_fuse --print-options lists every option).
init:
  # the MAV stands on the floor with its rotors spinning: the standstill test must tolerate
  # their vibration (1.3 m/s^2, 0.1 rad/s per-axis std in V1_01's first seconds)
  static_accel_std: 1.5
  static_gyro_std: 0.12
vo:
  # indoor room at 1-4 m: close walls leave the view fast, so keyframe more often
  keyframe_parallax_px: 20.0
