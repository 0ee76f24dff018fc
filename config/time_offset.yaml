# The defaults plus the filter's estimate of the VO's clock offset (filter.estimate_time_offset;
# README, "How the filter works"): for a VO whose stamps may be off against the IMU by tens of
# milliseconds (KITTI 00's S-PTAM poses: 113 ms early). `python -m bench.run_sweeps --config
# config/time_offset.yaml` gives the sweeps' "with the clock offset" table;
# `vio_fuse --config config/time_offset.yaml ...`, or the node's --params-file.
vio_node:
  ros__parameters:
    filter:
      estimate_time_offset: true
