"""The modules that become the bundle's ONNX graphs: one prefix graph, one graph per expert.

PrefixGraph:  images, image_masks, tokens, token_mask[, state] ->
              prefix_k, prefix_v (L, Hkv, P, hd), prefix_mask (P,), router_probs (N,), expert () int64
ExpertGraph:  noise (H, D), prefix_k, prefix_v, prefix_mask -> actions (H, D) normalized
              (pi0: the state token's K/V are the cache's last entry, made by the prefix graph)
              [, trajectory (T+1, H, D) when built for tests]

In an expert graph the shared FFN and expert k are one GeGLU of twice the width: gate and
up stacked, the 0.5 factors folded into the down projection. This is exact for top-1
(the renormalized weight of the single chosen expert is 1). The stacking is a Concat of
the shared half and the expert half, so the shared half stays a separate initializer that
the bundle stores once for all experts. The T Euler steps are unrolled, and every
time-dependent quantity (time MLP -> adaRMS scale/shift/gate) is precomputed per step.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from export.model import GeGLU, KinRTPolicy, MoEFFN


class PrefixGraph(nn.Module):
    def __init__(self, policy: KinRTPolicy):
        super().__init__()
        self.policy = policy

    def forward(self, images, image_masks, tokens, token_mask, state=None):
        # Unbatched IO: images (C, 3, S, S), image_masks (C,), tokens/token_mask (L,), state (D,)
        k, v, mask, routing = self.policy.prefix(
            images[None], image_masks[None], tokens[None], token_mask[None], None if state is None else state[None]
        )
        probs = routing[1][0] if routing is not None else torch.ones(1)  # dense: one "expert"
        return k[:, 0], v[:, 0], mask[0], probs, probs.argmax()


class FoldedFFN(nn.Module):
    """0.5 * shared(x) + 0.5 * expert(x) as one GeGLU of width 2*hidden (exact for top-1).

    Weights are kept in MatMul layout (in, out) so the graph is MatMul(x, Concat(shared, expert))
    with no transposes; the shared halves are identical bytes in every expert graph.
    """

    EXPERT_PARAMS = ("gate_expert", "up_expert", "down_expert")

    def __init__(self, moe: MoEFFN, expert: int):
        super().__init__()
        shared, routed = moe.shared, moe.experts[expert]
        t = lambda w, scale=1.0: nn.Parameter((scale * w.detach()).t().contiguous())
        self.gate_shared, self.gate_expert = t(shared.gate.weight), t(routed.gate.weight)  # (W, hidden)
        self.up_shared, self.up_expert = t(shared.up.weight), t(routed.up.weight)
        self.down_shared, self.down_expert = t(shared.down.weight, 0.5), t(routed.down.weight, 0.5)  # (hidden, W)

    def forward(self, x):
        gate = torch.cat([self.gate_shared, self.gate_expert], 1)  # (W, 2*hidden)
        up = torch.cat([self.up_shared, self.up_expert], 1)
        down = torch.cat([self.down_shared, self.down_expert], 0)  # (2*hidden, W)
        return torch.matmul(F.gelu(torch.matmul(x, gate), approximate="tanh") * torch.matmul(x, up), down)


class ExpertGraph(nn.Module):
    def __init__(self, policy: KinRTPolicy, expert: int, steps: int, trajectory: bool = False):
        super().__init__()
        self.policy = policy
        self.steps = steps
        self.trajectory = trajectory
        dense = policy.cfg.num_experts == 0  # dense baseline: the shared FFN alone
        self.ffns = nn.ModuleList(layer.ffn.shared if dense else FoldedFFN(layer.ffn, expert) for layer in policy.expert_layers)
        with torch.no_grad():
            t = torch.tensor([1.0 - i / steps for i in range(steps)])
            mods = policy.modulations(t)  # pi0.5: (T, L, 2, 3, W), (T, 3, W); pi0: the folded time bias (T, W)
        self.pi0 = policy.pi0
        self.register_buffer("layer_mods", mods if self.pi0 else mods[0])
        self.register_buffer("final_mods", mods if self.pi0 else mods[1])

    def forward(self, noise, prefix_k, prefix_v, prefix_mask):
        # noise (H, D); prefix_k/v (L, Hkv, P, hd); prefix_mask (P,)
        k, v = prefix_k[:, None], prefix_v[:, None]  # (L, 1, Hkv, P, hd)
        positions, allowed = self.policy.suffix_geometry(prefix_mask[None])
        x, dt, xs = noise[None], -1.0 / self.steps, [noise]
        for i in range(self.steps):  # unrolled: fixed T
            mods = self.layer_mods[i : i + 1] if self.pi0 else (self.layer_mods[i : i + 1], self.final_mods[i : i + 1])
            x = x + dt * self.policy.velocity(x, k, v, positions, allowed, mods, list(self.ffns))
            xs.append(x[0])
        return (x[0], torch.stack(xs)) if self.trajectory else x[0]


def unfolded_reference(moe: MoEFFN, expert: int) -> nn.Module:
    """The MoE FFN with expert `expert` forced: what FoldedFFN must equal."""

    class Forced(nn.Module):
        def forward(self, x):
            w = F.one_hot(torch.full((x.shape[0],), expert), len(moe.experts)).float()
            return moe(x, w)

    return Forced()


__all__ = ["PrefixGraph", "ExpertGraph", "FoldedFFN", "unfolded_reference", "GeGLU"]
