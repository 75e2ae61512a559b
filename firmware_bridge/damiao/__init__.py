"""Damiao DM motors (the DIYRobot's base and lift): ``frames`` (the DM CAN protocol, pure functions), ``protocol``
(its ``MotorProtocol``) and ``virtual`` (its simulated motor, for tests and the virtual robot)."""
