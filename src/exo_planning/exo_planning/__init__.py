"""Robot model, forward/inverse kinematics, trajectories, ADL task definitions and the task sequencer of the wheelchair exoskeleton."""
