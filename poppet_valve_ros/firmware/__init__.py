"""Firmware emulator of the valve: the simulated valve on the CAN bus (knows no ROS)."""
