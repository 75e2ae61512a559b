"""firmware_bridge: the DIYRobot's Damiao CAN motors, spoken byte for byte and driven fail-safe.

It knows nothing of models: ``protocol`` (pure frame encode/decode), ``motor_table``
(which motor drives which joint, and the limits), ``bus`` (the driver: safe enable,
request/response cycles, limits, shutdown), ``watchdog`` (when to stop), and
``virtual_firmware`` (simulated motors with fault injection for tests and
``--robot virtual``).
"""

from firmware_bridge.bus import CommandResult, JointState, MotorBus, ShutdownReport
from firmware_bridge.errors import BridgeError, MotorSetupError, MotorSilentError, MotorTableError, ProtocolError, SafeStateError
from firmware_bridge.motor_table import MotorTable
from firmware_bridge.virtual_firmware import VirtualFirmware
from firmware_bridge.watchdog import Trip, TripKind

__all__ = [
    "BridgeError",
    "CommandResult",
    "JointState",
    "MotorBus",
    "MotorSetupError",
    "MotorSilentError",
    "MotorTable",
    "MotorTableError",
    "ProtocolError",
    "SafeStateError",
    "ShutdownReport",
    "Trip",
    "TripKind",
    "VirtualFirmware",
]
