"""RobStride motors (the DIYRobot's arms): ``frames`` (the 29-bit private protocol, pure functions), ``protocol``
(its ``MotorProtocol``), ``at_adapter`` (the serial USB-CAN "AT" adapter, python-can interface ``robstride_at``) and
``virtual`` (its simulated motor, for tests and the virtual robot)."""
