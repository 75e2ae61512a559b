"""The one interface the bus driver speaks to every motor family through.

A family (Damiao, RobStride...) implements ``MotorProtocol`` as pure frame
builders and decoders: no I/O, no state. The bus never imports a family's
protocol module; it asks the registry, ``families.protocol_for(motor.family)``. ``Feedback`` is the
family-neutral reply record the bus and the watchdog judge.

Start-up configuration (mapping-range read-back, motor-side timeout and
protections, control mode) is a list of ``SetupStep`` per motor, run by the
bus in rounds across motors so a silent or misconfigured motor is named.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import Enum
from typing import TYPE_CHECKING

from firmware_bridge.frame import Frame

if TYPE_CHECKING:
    from firmware_bridge.motor_table import JointMotor, MotorTable


@dataclass(frozen=True)
class Status:
    """What a reply says about the motor itself: enabled, its mode, the fault bits set (by name)."""

    enabled: bool
    mode: str | None = None  # family-specific mode name; None where the family's feedback carries none
    faults: frozenset[str] = frozenset()
    code: int = 0  # the raw state/fault bits, for messages

    @property
    def is_fault(self) -> bool:
        return bool(self.faults)

    @property
    def name(self) -> str:
        """Faults by name, else ENABLED / DISABLED."""
        if self.faults:
            return "+".join(sorted(self.faults))
        return "ENABLED" if self.enabled else "DISABLED"


DISABLED = Status(enabled=False)


@dataclass(frozen=True)
class Feedback:
    motor_id: int  # as the frame names it
    position: float  # rad, motor side
    velocity: float  # rad/s, motor side
    torque: float  # Nm
    temperature: float  # deg C (rotor, or the family's only temperature)
    status: Status


class StepKind(Enum):
    CHECK = "check"  # read; the value must equal ``value`` (else ``mismatch``)
    WRITE = "write"  # write; the reply must echo ``value``
    ENSURE = "ensure"  # read; write ``value`` where it differs
    SET = "set"  # write (answered by a state reply, not an echo), then read back: must equal ``value``


@dataclass(frozen=True)
class SetupStep:
    kind: StepKind
    param: int
    name: str
    value: int | float
    mismatch: Callable[[str, int | float], str]  # (motor label, value read) -> why the motor is refused
    rel_tol: float = 0.0  # CHECK of a float parameter


class MotorProtocol(ABC):
    """Frames for one motor family. ``motor`` is a table ``JointMotor`` (ids, model ranges)."""

    family: str
    extended_ids: bool  # 29-bit CAN ids

    # --- routing -----------------------------------------------------------------------------------------

    @abstractmethod
    def reply_key(self, motor: JointMotor) -> int:
        """The key that this motor's replies carry (see ``sender``)."""

    @abstractmethod
    def sender(self, arbitration_id: int, is_extended_id: bool) -> int | None:
        """The reply key a received frame's id names, or None when it is no reply of this family."""

    # --- control and feedback ----------------------------------------------------------------------------

    @abstractmethod
    def mit(self, motor: JointMotor, position: float, velocity: float, kp: float, kd: float, torque: float) -> Frame:
        """An MIT command in motor units (rad, rad/s, Nm/rad, Nm*s/rad, Nm)."""

    @abstractmethod
    def feedback(self, motor: JointMotor, arbitration_id: int, data: bytes) -> Feedback:
        """Decode a state reply; raises ``ProtocolError`` when it does not decode."""

    def fault_report(self, motor: JointMotor, arbitration_id: int, data: bytes) -> frozenset[str] | None:
        """The faults (by name) a frame the motor sends unasked reports, or None when it is no such report.

        The bus keeps them on the motor's status until its faults are cleared.
        """
        return None

    @abstractmethod
    def request_state(self, motor: JointMotor) -> Frame:
        """Ask for a state reply without commanding anything."""

    # --- system commands (each answered by a state reply) ------------------------------------------------

    @abstractmethod
    def enable(self, motor: JointMotor) -> Frame: ...

    @abstractmethod
    def disable(self, motor: JointMotor) -> Frame: ...

    @abstractmethod
    def clear_faults(self, motor: JointMotor) -> Frame: ...

    @abstractmethod
    def set_zero(self, motor: JointMotor) -> Frame: ...

    # --- parameters --------------------------------------------------------------------------------------

    @abstractmethod
    def read_param(self, motor: JointMotor, param: int) -> Frame: ...

    @abstractmethod
    def write_param(self, motor: JointMotor, param: int, value: int | float) -> Frame: ...

    @abstractmethod
    def param_reply(self, motor: JointMotor, arbitration_id: int, data: bytes, param: int, write: bool) -> int | float | None:
        """The value a reply to a read (or write) of ``param`` carries, or None when the frame is not that reply."""

    @abstractmethod
    def setup(self, motor: JointMotor, table: MotorTable) -> Sequence[SetupStep]:
        """Start-up steps: check the mapping ranges, set the motor-side protections and the control mode."""
