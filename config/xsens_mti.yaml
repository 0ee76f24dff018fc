%YAML:1.0
# Xsens MTi-class MEMS IMU (datasheet-level figures), Kalibr imu.yaml convention.
sensor_type: imu
comment: Xsens MTi-class IMU (used to synthesise an IMU for KITTI)
rate_hz: 100
gyroscope_noise_density: 1.75e-04     # [rad/s/sqrt(Hz)]  (0.01 deg/s/sqrt(Hz))
gyroscope_random_walk: 2.0e-05        # [rad/s^2/sqrt(Hz)]
accelerometer_noise_density: 1.0e-03  # [m/s^2/sqrt(Hz)]  (~100 ug/sqrt(Hz))
accelerometer_random_walk: 2.0e-04    # [m/s^3/sqrt(Hz)]
