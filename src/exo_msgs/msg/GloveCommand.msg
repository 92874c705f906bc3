# Command to the soft robotic glove (BioServo, switched on/off in the paper).
std_msgs/Header header

uint8 OPEN = 0
uint8 CLOSE = 1
# OPEN or CLOSE.
uint8 command
# Grip strength for CLOSE, fraction of the glove's maximum, 0..1 (1 = the paper's "on").
float32 grip_strength
