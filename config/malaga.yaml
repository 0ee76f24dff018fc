# vio_node parameters for the Málaga urban dataset as malaga_to_bag writes it: Bumblebee left
# camera 800x600 at 20 Hz (rectified: no distortion), Xsens MTi IMU at 100 Hz on /imu/data.
# `ros2 run vio_ros vio_node --ros-args --params-file config/malaga.yaml -r image:=/camera/image_raw
#  -r imu:=/imu/data -r camera_info:=/camera/camera_info`; `vio_run --config` reads it too.
vio_node:
  ros__parameters:
    vo_source: internal
    camera:
      # the camera looks forward from the IMU (optical z = body x), as the converter's frames
      T_BS: [0.0, 0.0, 1.0, 0.0,
             -1.0, 0.0, 0.0, 0.0,
             0.0, -1.0, 0.0, 0.0,
             0.0, 0.0, 0.0, 1.0]
      intrinsics: [621.18428, 621.18428, 404.0076, 309.05989]
      distortion: [0.0, 0.0, 0.0, 0.0]
      resolution: [800, 600]
    imu:
      # Xsens MTi-class figures (config/xsens_mti.yaml)
      accel_noise_density: 1.0e-3
      gyro_noise_density: 1.75e-4
      accel_random_walk: 2.0e-4
      gyro_random_walk: 2.0e-5
      rate_hz: 100.0
    filter:
      # the road holds the VO's unit (vo.ground_scale), so lambda barely wanders: a slower
      # random walk than the default 2e-3 (rendered KITTI 00: final lambda 2.5 % -> 1.1 %)
      scale_random_walk: 5.0e-4
    init:
      static_window_s: 0.5
    vo:
      # long drives: stricter triangulation and multi-view points cut the VO's scale drift
      # (rendered KITTI 00, 2.08 km: fused ATE 2.07 % -> 0.56 % of the path)
      triangulation_min_angle_deg: 1.5
      multi_view_points: true
      # a car: the camera's height above the road holds the map's unit (the VO's unit per 20 s
      # within +-2.5 % over 2 km instead of 0.274 -> 0.315; fused ATE 0.55 % -> 0.29 %)
      ground_scale: true
