"""firmware_bridge: the DIYRobot's CAN motors, spoken byte for byte and driven fail-safe.

It knows nothing of models: ``motor_table`` (which motor drives which joint, its family and
model, and the limits), ``bus`` (the driver: safe enable, request/response cycles, limits,
shutdown), ``watchdog`` (when to stop) and ``motor_protocol`` (the one interface the bus
speaks to every motor through, and the family-neutral ``Feedback``). Damiao: ``protocol``
(the DM protocol, pure frame encode/decode), ``damiao`` (its ``MotorProtocol``) and
``virtual_firmware`` (simulated Damiao motors with fault injection for tests and ``--robot
virtual``). RobStride, the DIYRobot's arms: ``robstride`` (its 29-bit protocol, pure
functions), ``robstride_motor`` (its ``MotorProtocol``), ``robstride_at`` (its serial USB-CAN
"AT" adapter as the python-can interface ``robstride_at``) and ``virtual_robstride``
(simulated RobStride motors). A table's ``family = "robstride"`` motors are driven by the
same bus, over any python-can interface. ``virtual_robot`` builds the virtual motors of every
family a table names (``--robot virtual``), its ``robstride_at`` channels over a ``serial_cable``
(a pty null-modem link) so the AT bytes are exercised too.
"""

import importlib

# Public names, imported on first use so that ``firmware_bridge.errors`` stays light (no python-can, no numpy).
_EXPORTS = {
    "BridgeError": "errors",
    "MotorSetupError": "errors",
    "MotorSilentError": "errors",
    "MotorTableError": "errors",
    "ProtocolError": "errors",
    "SafeStateError": "errors",
    "CommandResult": "bus",
    "JointState": "bus",
    "MotorBus": "bus",
    "ShutdownReport": "bus",
    "MotorTable": "motor_table",
    "Feedback": "motor_protocol",
    "MotorProtocol": "motor_protocol",
    "Trip": "watchdog",
    "TripKind": "watchdog",
    "VirtualFirmware": "virtual_firmware",
    "RobStrideATBus": "robstride_at",
    "VirtualRobstride": "virtual_robstride",
    "VirtualRobot": "virtual_robot",
    "SerialCable": "serial_cable",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'firmware_bridge' has no attribute {name!r}")
    return getattr(importlib.import_module(f"firmware_bridge.{_EXPORTS[name]}"), name)
