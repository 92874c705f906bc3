# One torque command for the actuated joints, the answer to one joint state.
# header.stamp: the stamp of the sensor_msgs/JointState this command answers (sim time in
#               simulation), so a lockstep simulator and the recorder can pair them.
# header.frame_id: unused (empty).
std_msgs/Header header

# Names of the commanded joints, in the order of effort. The controller sends the three
# actuated joints: shoulder_abduction, shoulder_flexion, elbow_flexion.
string[] name

# Joint torque per joint, N m (already saturated by the safety supervisor).
float64[] effort
