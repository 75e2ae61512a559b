"""firmware_bridge: the DIYRobot's Damiao CAN motors, spoken byte for byte and driven fail-safe.

It knows nothing of models: ``protocol`` (pure frame encode/decode), ``motor_table``
(which motor drives which joint, and the limits), ``bus`` (the driver: safe enable,
request/response cycles, limits, shutdown), ``watchdog`` (when to stop), and
``virtual_firmware`` (simulated motors with fault injection for tests and
``--robot virtual``).
"""
