"""The virtual robot, for rehearsal and tests: never imported by the production path (an import-linter contract).

``server`` (the one virtual-motor server), ``robot`` (``--robot virtual``), ``operator`` (a hand on the virtual
joints, for calibration), ``serial_cable`` (a pty null-modem link for the AT adapter)."""
