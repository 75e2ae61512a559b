"""The modules that become the bundle's ONNX graphs: one prefix graph, one graph per expert.

PrefixGraph:  images, image_masks, tokens, token_mask[, state] ->
              prefix_k, prefix_v (L, Hkv, P, hd), prefix_mask (P,), router_probs (N,), expert () int64
ExpertGraph:  noise (H, D), prefix_k, prefix_v, prefix_mask, action_prefix (H, D), delay () -> actions (H, D) normalized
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
    """The unrolled Euler loop of one expert, with real-time chunking in the graph: the first ``delay`` actions are
    committed (``action_prefix``, normalized). A model trained with prefix conditioning sees them clean at time 0
    (per-token time constants, both precomputed); any other is inpainted (the committed region of x_t replaced by
    the committed actions noised to the step's time). delay = 0 computes exactly what the graph computed before."""

    def __init__(self, policy: KinRTPolicy, expert: int, steps: int, trajectory: bool = False):
        super().__init__()
        self.policy = policy
        self.steps = steps
        self.trajectory = trajectory
        self.prefix_conditioned = bool(policy.cfg.rtc_max_delay)
        dense = policy.cfg.num_experts == 0  # dense baseline: the shared FFN alone
        self.ffns = nn.ModuleList(layer.ffn.shared if dense else FoldedFFN(layer.ffn, expert) for layer in policy.expert_layers)
        with torch.no_grad():
            t = torch.tensor([1.0 - i / steps for i in range(steps)])
            mods = policy.modulations(t)  # pi0.5: (T, L, 2, 3, W), (T, 3, W); pi0: the folded time bias (T, W)
            clean = policy.modulations(torch.zeros(1))  # time 0: the committed actions' constants (prefix conditioning)
        self.pi0 = policy.pi0
        if self.prefix_conditioned and not self.pi0:  # each step's pieces side by side: one Where, one Split per step
            self.register_buffer("step_rows", self._rows(*mods))  # (T, 1, K)
            self.register_buffer("clean_rows", self._rows(*clean))  # (1, 1, K)
        elif self.pi0:
            self.register_buffer("layer_mods", mods)  # (T, W)
            self.register_buffer("clean_mods", clean)  # (1, W)
        else:
            self.register_buffer("layer_mods", mods[0])
            self.register_buffer("final_mods", mods[1])

    @staticmethod
    def _rows(layer_mods, final_mods):
        """(N, L, 2, 3, W), (N, 3, W) -> (N, 1, (6 L + 2) W): per layer attention gain, shift, gate, the FFN's, then the
        final norm's gain and shift (its gate is unused)."""
        return torch.cat([layer_mods.flatten(1), final_mods[:, :2].flatten(1)], 1)[:, None]

    def _mods(self, i: int, committed):
        """Step i's time constants; per token (time 0 where committed) for a prefix-conditioned model: one Where picks
        each token's row, one Split cuts it into the (1, H, W) pieces the layers take (no Gather per layer)."""
        if not self.prefix_conditioned:
            return self.layer_mods[i : i + 1] if self.pi0 else (self.layer_mods[i : i + 1], self.final_mods[i : i + 1])
        if self.pi0:  # (1, W) -> (1, H, W)
            return torch.where(committed, self.clean_mods[:, None], self.layer_mods[i : i + 1, None])
        rows = torch.where(committed, self.clean_rows, self.step_rows[i : i + 1])  # (1, H, K)
        pieces = rows.split(self.policy.cfg.expert_width, -1)
        return [pieces[6 * j : 6 * j + 6] for j in range(len(self.policy.expert_layers))], pieces[-2:]

    def forward(self, noise, prefix_k, prefix_v, prefix_mask, action_prefix, delay):
        # noise, action_prefix (H, D); prefix_k/v (L, Hkv, P, hd); prefix_mask (P,); delay () int64
        k, v = prefix_k[:, None], prefix_v[:, None]  # (L, 1, Hkv, P, hd)
        positions, allowed = self.policy.suffix_geometry(prefix_mask[None])
        committed = self.policy.committed(delay, 1)  # (1, H, 1)
        prefix, eps = action_prefix[None], noise[None]
        x, dt, xs = eps, -1.0 / self.steps, [noise]
        for i in range(self.steps):  # unrolled: fixed T
            t = 1.0 - i / self.steps
            x = self.policy.fix_committed(x, t, eps, prefix, committed, self.prefix_conditioned)
            x = x + dt * self.policy.velocity(x, k, v, positions, allowed, self._mods(i, committed), list(self.ffns))
            xs.append(x[0])
        x = self.policy.fix_committed(x, 0.0, eps, prefix, committed, self.prefix_conditioned)
        xs[-1] = x[0]
        return (x[0], torch.stack(xs)) if self.trajectory else x[0]


def unfolded_reference(moe: MoEFFN, expert: int) -> nn.Module:
    """The MoE FFN with expert `expert` forced: what FoldedFFN must equal."""

    class Forced(nn.Module):
        def forward(self, x):
            w = F.one_hot(torch.full((x.shape[0],), expert), len(moe.experts)).float()
            return moe(x, w)

    return Forced()


__all__ = ["PrefixGraph", "ExpertGraph", "FoldedFFN", "unfolded_reference", "GeGLU"]
