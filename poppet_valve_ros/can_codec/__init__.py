"""
CAN codec of the valve protocol: DBC-driven frames, E2E protection, typed errors.

Imports cantools and the standard library only (no python-can, no ROS).
:class:`ValveProtocol` encodes and decodes the frames of ``config/poppet_valve.dbc``;
:mod:`~poppet_valve_ros.can_codec.e2e` holds the CRC and the receiver state machine.
"""

from poppet_valve_ros.can_codec.e2e import crc8_sae_j1850
from poppet_valve_ros.can_codec.e2e import e2e_crc
from poppet_valve_ros.can_codec.e2e import E2EChecker
from poppet_valve_ros.can_codec.e2e import E2ECounter
from poppet_valve_ros.can_codec.e2e import E2EStatus
from poppet_valve_ros.can_codec.errors import FrameDecodeError
from poppet_valve_ros.can_codec.errors import FrameEncodeError
from poppet_valve_ros.can_codec.errors import FrameError
from poppet_valve_ros.can_codec.frames import DiagCounter
from poppet_valve_ros.can_codec.frames import Emergency
from poppet_valve_ros.can_codec.frames import ErrorCode
from poppet_valve_ros.can_codec.frames import FirmwareState
from poppet_valve_ros.can_codec.frames import Heartbeat
from poppet_valve_ros.can_codec.frames import SupplyCommand
from poppet_valve_ros.can_codec.frames import SupplyState
from poppet_valve_ros.can_codec.frames import tick_delta
from poppet_valve_ros.can_codec.frames import ValveCommand
from poppet_valve_ros.can_codec.frames import ValveMode
from poppet_valve_ros.can_codec.frames import ValveFlow
from poppet_valve_ros.can_codec.frames import ValvePressure
from poppet_valve_ros.can_codec.frames import ValveState
from poppet_valve_ros.can_codec.frames import wrap_tick
from poppet_valve_ros.can_codec.protocol import default_dbc_path
from poppet_valve_ros.can_codec.protocol import ValveProtocol

__all__ = [
    'crc8_sae_j1850', 'default_dbc_path', 'DiagCounter', 'e2e_crc', 'E2EChecker',
    'E2ECounter', 'E2EStatus', 'Emergency', 'ErrorCode', 'FirmwareState', 'FrameDecodeError',
    'FrameEncodeError', 'FrameError', 'Heartbeat', 'SupplyCommand', 'SupplyState',
    'tick_delta', 'ValveCommand', 'ValveFlow', 'ValveMode', 'ValvePressure', 'ValveProtocol',
    'ValveState', 'wrap_tick',
]
