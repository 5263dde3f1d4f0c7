"""
Valve-loop mode: the valve runs eq. (8) plus the feedforward itself, the host moves blocks.

:mod:`~poppet_valve_ros.valve_loop.link` is one ISO-TP endpoint (can-isotp's state machines
fed with the frames its owner receives); :mod:`~poppet_valve_ros.valve_loop.host` is the
host's side of a trial (download, start, upload, with refusals and retries). The block
layout is :mod:`~poppet_valve_ros.valve_loop.blocks`; the valve's side is in
:class:`poppet_valve_ros.firmware.emulator.ValveFirmware`. No ROS here.
"""
