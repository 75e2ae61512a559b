"""The bridge's exception tree, drawn once.

    BridgeError                     every failure the bridge raises on purpose
    ├── ProtocolError               a frame its motor protocol (Damiao, RobStride) does not allow
    ├── MotorTableError             the motor table file is invalid; the message names the field
    │   └── CalibrationError        a calibration file or recording is refused; the message names file, joint, field
    ├── MotorSetupError             start-up refused: a motor is misconfigured or outside its limits
    │   └── MotorSilentError        a motor did not answer; the message names it
    └── SafeStateError              the watchdog tripped and put the robot in its safe state (``.trip``)

The bridge knows nothing of models and never imports ``kinrt_edge``; the CLI
catches ``BridgeError`` beside its own ``KinRTError`` and prints either as one
clear message.
"""

from __future__ import annotations


class BridgeError(Exception):
    """Base of every error the bridge raises on purpose."""


class ProtocolError(BridgeError):
    pass


class MotorTableError(BridgeError):
    pass


class CalibrationError(MotorTableError):
    pass


class MotorSetupError(BridgeError):
    pass


class MotorSilentError(MotorSetupError):
    def __init__(self, message: str, joints: tuple[str, ...]):
        super().__init__(message)
        self.joints = joints


class SafeStateError(BridgeError):
    def __init__(self, trip):
        super().__init__(f"safe state: {trip}")
        self.trip = trip
