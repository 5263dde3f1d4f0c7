"""Poppet valve position control over CAN: PID + ILC-learned feedforward, for ROS 2 Jazzy."""

__version__ = "0.1.0"
