# Internal state of the joint controller for one control cycle (paper eqs. 10, 13, 16-20,
# 23-24). Every array is per joint, in the order of joint_names. These field names are the
# contract the recorder, the analysis and the GUI use.
# header.stamp: the stamp of the joint state this cycle answered.
std_msgs/Header header

string[] joint_names

# Desired joint position q_d, rad.
float64[] reference_position
# Desired joint velocity dq_d, rad/s.
float64[] reference_velocity
# Measured joint position q, rad.
float64[] position
# Measured joint velocity dq, rad/s.
float64[] velocity
# Tracking error e = q_d - q (the algorithm box's sign), rad.
float64[] error
# Error rate de/dt as used by the law (backward difference by default), rad/s.
float64[] error_rate
# Sliding surface S = de + k1 * integral(e) + k2 * e (eq. 10), rad/s.
float64[] sliding_surface
# Equivalent control u_eq = k1 e + k2 de (eq. 13), converted to joint torque, N m.
float64[] equivalent_control
# Switching control u - u_eq (eq. 16 for smc, rules 17-20 for fsmc, 0 for pd), N m.
float64[] switching_control
# Gravity compensation torque tau_g of eq. (23) for the active gravity mode, N m.
float64[] gravity_torque
# Commanded joint torque after the safety supervisor (eq. 24), N m.
float64[] effort

# Active control law: pd | smc | fsmc | asmc.
string controller
# Active gravity compensation: none | partial | full.
string gravity
# Supervisor state: ok | watchdog | fault | estop.
string safety_state
# Why the supervisor is not ok (empty when ok).
string safety_reason
