# tdarc-hil: the adaptive gains of every leg at one control cycle (arrays over legs,
# in the order of `legs`). The values are the control law's, in its adaptive units.
std_msgs/Header header  # stamp: the cycle's Unix time (the recording's log time)
int64 cycle             # loop cycle number
string[] legs           # the config's leg names
float64[] beta0_hat     # adaptive gain beta0_hat
float64[] beta1_hat     # adaptive gain beta1_hat
float64[] c             # robust gain c = beta0_hat + beta1_hat ||xi|| (ARTDC: its c)
float64[] s_norm        # ||s||, the sliding variable's norm
float64[] xi_norm       # ||xi||, the state's norm
uint8[] at_upper        # bit 0 beta0_hat (or ARTDC's c) on beta_max, bit 1 beta1_hat, bit 2 c on c_max
