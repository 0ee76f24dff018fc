# vio_node parameters for the EuRoC MAV (ADIS16448 IMU at 200 Hz, VI-Sensor cam0 752x480 at
# 20 Hz). `ros2 run vio_ros vio_node --ros-args --params-file config/euroc.yaml`; the offline
# tools read the same file (`vio_run --config config/euroc.yaml`; they take the filter, init and
# vo sections and get the camera from the dataset). Unlisted options keep their defaults
# (`vio_fuse --print-options`).
vio_node:
  ros__parameters:
    vo_source: internal
    camera:
      # cam0 in the body (IMU) frame, 4x4 row-major, from the dataset's cam0/sensor.yaml
      T_BS: [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975,
             0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768,
             -0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949,
             0.0, 0.0, 0.0, 1.0]
      intrinsics: [458.654, 457.296, 367.215, 248.375]
      distortion: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
      resolution: [752, 480]
    imu:
      accel_noise_density: 2.0e-3
      gyro_noise_density: 1.6968e-04
      accel_random_walk: 3.0e-3
      gyro_random_walk: 1.9393e-05
      rate_hz: 200.0
    init:
      # the MAV stands on the floor with its rotors spinning: the standstill test must tolerate
      # their vibration (up to 1.3 m/s^2 and 0.1 rad/s per-axis std in V1_01's first seconds)
      static_accel_std: 1.5
      static_gyro_std: 0.12
    vo:
      # no gyro rotation priors in the local BA: on the V1_01 render they made it worse from
      # 0.5 s (final lambda 2.49 -> 4.72 %, VO ATE 0.038 -> 0.148 m, fused ATE 0.073 -> 0.165 m);
      # that render's images follow the ground truth while its IMU is the real one, and the
      # two rotations differ by 1.43 mrad per 0.25 s (median), so it cannot judge them (README)
      ba_gyro_prior: false
      # a room at 1-4 m: near walls leave the view fast, so keyframe more often
      keyframe_parallax_px: 20.0
      # a room is seen again and again: points found again hold the map's unit (rendered V1_01:
      # lambda within 2.7 % from 20 s on instead of 4.8 %, final 2.0 % instead of 3.5 %)
      reuse_map_points: true
