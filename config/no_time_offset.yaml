# The defaults without the filter's estimate of the VO's clock offset (filter.estimate_time_offset,
# on by default; README, "How the filter works"): the filter as it was before 2026-12-18, for a
# VO known to be stamped on the IMU's clock or to compare. `python -m bench.run_sweeps --config
# config/no_time_offset.yaml` gives the sweeps' "without the clock offset" table;
# `vio_fuse --config config/no_time_offset.yaml ...`, or the node's --params-file.
vio_node:
  ros__parameters:
    filter:
      estimate_time_offset: false
