"""The project's exception tree, drawn once.

    KinRTError                      every error we raise on purpose
    ├── BundleError                 a bundle file is missing, altered, or the wrong version
    ├── CheckpointError             a checkpoint cannot be read or is not a KinRT checkpoint
    ├── ExportError                 export refused or parity failed
    ├── ObservationError            an observation does not match what the policy expects
    ├── RobotMismatchError          a bundle does not fit the robot (joints, dims, rate)
    ├── ConfigError                 a config file (motor table, ...) is invalid
    ├── SafetyError                 the safety layer refused to let anything through
    └── RemotePolicyError           a policy server cannot be reached, dropped the link, timed out or refused a request

``firmware_bridge`` keeps its own tree under ``firmware_bridge.errors`` (root
``BridgeError``): it knows nothing of models and never imports ``kinrt_edge``. The
CLI prints an error of either tree as one line and exits 1.
"""


class KinRTError(Exception):
    """Base of every error raised on purpose; the CLI prints its message and exits non-zero."""


class BundleError(KinRTError):
    pass


class CheckpointError(KinRTError):
    pass


class ExportError(KinRTError):
    pass


class ObservationError(KinRTError):
    pass


class RobotMismatchError(KinRTError):
    pass


class ConfigError(KinRTError):
    pass


class SafetyError(KinRTError):
    pass


class RemotePolicyError(KinRTError):
    pass
