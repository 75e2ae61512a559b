"""One Euler step as its own graph: the alternative to unrolling T steps (the `unrolled` study).

StepGraph: x (H, D), prefix_k, prefix_v, prefix_mask, layer_mods (L, 2, 3, W), final_mods (3, W) -> x_next (H, D).
The time-dependent modulations become inputs (one row of the (T, ...) tables per call).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx_ir as ir
import torch
from torch import nn

from export.checkpoint import load_checkpoint
from export.exporter import to_ir
from export.graphs import FoldedFFN
from export.model import KinRTPolicy
from kinrt_edge.core.graph_io import CACHE_INPUTS

STEP_INPUTS = ["x", *CACHE_INPUTS, "layer_mods", "final_mods"]  # x: the noise at step 0, then each step's output


class StepGraph(nn.Module):
    def __init__(self, policy: KinRTPolicy, expert: int, steps: int):
        super().__init__()
        self.policy = policy
        self.dt = -1.0 / steps
        dense = policy.cfg.num_experts == 0  # dense baseline: the shared FFN alone, as in export.graphs.ExpertGraph
        self.ffns = nn.ModuleList(layer.ffn.shared if dense else FoldedFFN(layer.ffn, expert) for layer in policy.expert_layers)

    def forward(self, x, prefix_k, prefix_v, prefix_mask, layer_mods, final_mods):
        positions, allowed = self.policy.suffix_geometry(prefix_mask[None])
        mods = (layer_mods[None], final_mods[None])  # batch of one
        v = self.policy.velocity(x[None], prefix_k[:, None], prefix_v[:, None], positions, allowed, mods, list(self.ffns))
        return x + self.dt * v[0]


def export_step_graph(checkpoint: Path, steps: int, out_dir: Path, expert: int = 0) -> tuple[Path, np.ndarray, np.ndarray]:
    """Write step.onnx (+ data) for `expert`; return its path and the (T, ...) modulation tables."""
    ckpt = load_checkpoint(checkpoint)
    policy, cfg = ckpt.model.eval(), ckpt.config
    with torch.no_grad():
        t = torch.tensor([1.0 - i / steps for i in range(steps)])
        layer_mods, final_mods = policy.modulations(t)  # (T, L, 2, 3, W), (T, 3, W)
    P = cfg.prefix_len
    example = (
        torch.randn(cfg.horizon, cfg.action_dim),
        torch.randn(cfg.depth, cfg.num_kv_heads, P, cfg.head_dim),
        torch.randn(cfg.depth, cfg.num_kv_heads, P, cfg.head_dim),
        torch.ones(P, dtype=torch.bool),
        layer_mods[0],
        final_mods[0],
    )
    model = to_ir(StepGraph(policy, expert, steps).eval(), example, STEP_INPUTS, ["x_next"])
    path = out_dir / "step.onnx"
    ir.save(model, path, external_data="step.data")
    return path, layer_mods.numpy(), final_mods.numpy()
