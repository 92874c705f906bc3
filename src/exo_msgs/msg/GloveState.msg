# What the glove reports.
std_msgs/Header header

uint8 OPEN = 0
uint8 CLOSING = 1
uint8 CLOSED = 2
uint8 OPENING = 3
# One of OPEN, CLOSING, CLOSED, OPENING.
uint8 state
# Grip strength being applied, fraction 0..1.
float32 grip_strength
# True when an object is held (simulation: the bottle is attached to the hand).
bool holding_object
# Mass held in the hand, kg (simulation only; 0 when unknown).
float64 payload_mass
