"""Simulated wheelchair exoskeleton (rigid-body arm, human arm, bottle, friction, actuator and encoder models) and the 2-DOF benchmark plant."""
