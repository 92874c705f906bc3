"""Serial protocol, bridge node and emulated device for the exoskeleton's Arduino Due and the robotic glove."""
