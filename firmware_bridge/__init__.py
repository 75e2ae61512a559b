"""firmware_bridge: the DIYRobot's CAN motors, spoken byte for byte and driven fail-safe.

It knows nothing of models. Family-neutral, at the top: ``motor_table`` (which motor drives
which joint, its family and model, and the limits), ``bus`` (the driver: safe enable,
request/response cycles, limits, shutdown), ``watchdog`` (when to stop), ``calibration``,
``motor_protocol`` (the one interface the bus speaks to every motor through, and the
family-neutral ``Feedback``) and ``families`` (the registry: a table's ``family`` -> its package).

One package per motor family, each with ``frames`` (its CAN frames, pure functions),
``protocol`` (its ``MotorProtocol``) and ``virtual`` (its simulated motor): ``damiao`` (the
base and lift) and ``robstride`` (the arms; also ``at_adapter``, its serial USB-CAN "AT"
adapter as the python-can interface ``robstride_at``).

``rehearsal``, never imported by the production path: ``server`` (the one virtual-motor server
every family's virtual motor plugs into: thread, timing, fault injection), ``robot`` (the virtual
robot of any table, ``--robot virtual``; its ``robstride_at`` channels over a ``serial_cable``, a
pty null-modem link, so the AT bytes are exercised too) and ``operator`` (a hand that moves the
virtual joints, for calibration).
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
    "VirtualFirmware": "damiao.virtual",
    "RobStrideATBus": "robstride.at_adapter",
    "VirtualRobstride": "robstride.virtual",
    "VirtualMotorServer": "rehearsal.server",
    "VirtualRobot": "rehearsal.robot",
    "SerialCable": "rehearsal.serial_cable",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'firmware_bridge' has no attribute {name!r}")
    return getattr(importlib.import_module(f"firmware_bridge.{_EXPORTS[name]}"), name)
