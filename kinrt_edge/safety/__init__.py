"""The safety layer between the policy and the motors (sim and robot alike).

    layer = SafetyLayer(control_hz=20.0)
    result = layer.check(chunk, start=last_command, start_velocity=last_step / dt)
    result.targets          # (H, 14): safe to send, in order
    result.interventions    # what changed and why (Intervention values)
    result.rejected         # True: nothing safe was found, the chunk holds the current pose
"""

from kinrt_edge.safety.interventions import Intervention, Reason, count_by_reason
from kinrt_edge.safety.layer import SafetyConfig, SafetyLayer, SafetyResult

__all__ = ["Intervention", "Reason", "SafetyConfig", "SafetyLayer", "SafetyResult", "count_by_reason"]
