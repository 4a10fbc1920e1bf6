# tdarc-hil: the control loop's timing over its last window_cycles cycles, in microseconds
# (NaN while the window is empty; 0 in lock-step runs, which have no wall-clock timing).
std_msgs/Header header   # stamp: the last cycle's Unix time
int64 cycle              # the last cycle read
uint32 window_cycles     # cycles in the window (at most 1000)
float64 lateness_p50_us  # wake-up minus deadline
float64 lateness_p99_us
float64 lateness_max_us
float64 compute_p50_us   # replies in to torque frames out
float64 compute_p99_us
float64 compute_max_us
float64 end_to_end_p50_us  # SYNC sent to torque frames sent
float64 end_to_end_p99_us
float64 end_to_end_max_us
int64 overruns           # overruns so far
int64 skipped_periods    # periods skipped so far
float64 cycles_per_s     # cycles the telemetry worker read per second
uint64 ring_dropped      # cycles the telemetry ring refused (the worker fell behind)
