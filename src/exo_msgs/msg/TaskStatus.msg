# Status of the ADL task sequencer, published while idle and while a task runs.
std_msgs/Header header

# Name of the task (drinking, eating, ...); empty when idle.
string task
# Current phase name from the task file (initial_hold, reach_grasp, grasp, ...).
string phase
# Index of the current phase, from 0.
uint32 phase_index
# Fraction of the task completed, 0..1.
float32 progress
# Time since the goal was accepted, in the clock the system runs on, s.
float64 elapsed
# Total task duration, s.
float64 duration
# idle | running | succeeded | canceled | aborted
string state
# Why a new goal would be refused now (e-stop, controller fault, a task running, no
# recent controller state); empty when one would be accepted.
string refusal
