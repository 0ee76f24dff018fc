# vio_ros options for the Málaga urban dataset (car, Bumblebee left camera 800x600 at 20 Hz,
# Xsens MTi IMU at 100 Hz): the settings a Málaga run relies on (today equal to the defaults).
filter:
  imu_noise_inflation: 3.0
init:
  static_window_s: 0.5
vo:
  max_features: 400
