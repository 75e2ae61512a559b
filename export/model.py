"""The KinRT policy in torch: a pi0.5-style Mixture-of-Transformers with a routed action expert.

Reading order, bottom-up:
    RMSNorm, AdaRMSNorm, GeGLU, MoEFFN         building blocks
    rope, attend                               attention math (MQA, boolean masks)
    VisionTower                                SigLIP-style ViT, one pass per camera
    PrefixLayer, ExpertLayer                   one MoT layer of each stream
    KinRTPolicy                                embed_prefix -> encode_prefix (K/V cache) -> route -> velocity

The model splits where the compute splits (as openpi does): the prefix runs once and
leaves per-layer K/V; each denoising step runs only the action-expert stream against
that cache. The prefix is blind to the suffix, so this is exactly the joint MoT forward.
Training uses the same functions, so export and training cannot drift apart.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from kinrt_edge.core.config import KinRTConfig

MASKED = -1e9  # attention logit for disallowed keys


class RMSNorm(nn.Module):
    """Gemma RMSNorm: fp32 variance, x * rsqrt(mean(x^2) + eps) * (1 + weight)."""

    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.zeros(dim))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        xf = x.float()
        return (xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + self.eps)).type_as(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.normalize(x) * (1.0 + self.weight)


class AdaRMSNorm(nn.Module):
    """pi0.5 adaptive RMSNorm: a dense layer on the time condition gives (scale, shift, gate).

    out = norm(x) * gain + shift with gain = 1 + scale; the caller adds its branch as x + y * gate.
    The modulation depends on time only, so export computes it once per Euler step as a constant.
    """

    def __init__(self, dim: int, cond_dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.dense = nn.Linear(cond_dim, 3 * dim)

    def modulation(self, cond: torch.Tensor) -> torch.Tensor:
        # (B, [S,] 3, dim): gain, shift, gate. The gain (1 + scale) is made here, with the constants, so a graph that
        # selects modulations at run time (per-token time, RTC) has no Add per norm.
        scale, shift, gate = self.dense(cond).unflatten(-1, (3, -1)).unbind(-2)
        return torch.stack([1.0 + scale, shift, gate], -2)

    def forward(self, x: torch.Tensor, mod) -> torch.Tensor:
        # x (B, S, dim); mod: a table (B, 3, dim) or per token (B, S, 3, dim) (training-time RTC: committed actions at
        # time 0), or its pieces (gain, shift, ...), each (B, 1 | S, dim)
        gain, shift = piece(mod, 0), piece(mod, 1)
        xf = x.float()
        y = (xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + self.eps)).type_as(x)
        return y * gain + shift


def piece(mod, j: int) -> torch.Tensor:
    """Piece ``j`` (B, 1 | S, dim) of a modulation: a table (B, [S,] n, dim) or an already split sequence."""
    if not isinstance(mod, torch.Tensor):
        return mod[j]
    return mod[:, None, j] if mod.dim() == 3 else mod[:, :, j]


class GeGLU(nn.Module):
    """Gemma FFN: down(gelu_tanh(gate(x)) * up(x)), no biases."""

    def __init__(self, width: int, hidden: int):
        super().__init__()
        self.gate = nn.Linear(width, hidden, bias=False)
        self.up = nn.Linear(width, hidden, bias=False)
        self.down = nn.Linear(hidden, width, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.down(F.gelu(self.gate(x), approximate="tanh") * self.up(x))


class MoEFFN(nn.Module):
    """KinRT's action-expert FFN: 0.5 * shared(x) + 0.5 * sum_k w_k * expert_k(x).

    ``expert_weights`` (B, N) holds the renormalized top-K weights, zero elsewhere; the same
    weights serve every layer (global routing). With N = 0 it is the dense shared FFN alone.
    """

    def __init__(self, width: int, hidden: int, num_experts: int):
        super().__init__()
        self.shared = GeGLU(width, hidden)
        self.experts = nn.ModuleList(GeGLU(width, hidden) for _ in range(num_experts))

    def forward(self, x: torch.Tensor, expert_weights: torch.Tensor | None) -> torch.Tensor:
        if len(self.experts) == 0:
            return self.shared(x)
        # Sparse dispatch: each expert runs only on the rows routed to it (eager only; export folds instead).
        routed = torch.zeros_like(x)
        for k, expert in enumerate(self.experts):
            rows = torch.nonzero(expert_weights[:, k]).flatten()
            if rows.numel():
                routed = routed.index_add(0, rows, expert_weights[rows, k, None, None] * expert(x[rows]))
        return 0.5 * self.shared(x) + 0.5 * routed


def rope(x: torch.Tensor, positions: torch.Tensor, theta: float) -> torch.Tensor:
    """Rotary embedding (rotate-half convention). x (B, h, S, hd), positions (B, S) integer."""
    half = x.shape[-1] // 2
    inv_freq = theta ** (-torch.arange(half, dtype=torch.float32, device=x.device) / half)  # (half,)
    angles = positions.to(torch.float32)[..., None] * inv_freq  # (B, S, half)
    sin, cos = angles.sin()[:, None], angles.cos()[:, None]  # (B, 1, S, half)
    x1, x2 = x.chunk(2, dim=-1)  # one Split in the graph, not two Slices
    return torch.cat([x1 * cos - x2 * sin, x2 * cos + x1 * sin], dim=-1)


def attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, allowed: torch.Tensor | None) -> torch.Tensor:
    """Grouped-query attention. q (B, Hq, Sq, hd); k, v (B, Hkv, Sk, hd); allowed (B, Sq, Sk) bool or None.

    Returns (B, Sq, Hq*hd).
    """
    B, Hq, Sq, hd = q.shape
    Hkv = k.shape[1]
    q = q.reshape(B, Hkv, Hq // Hkv, Sq, hd)  # (B, Hkv, G, Sq, hd)
    scores = torch.matmul(q, k[:, :, None].transpose(-1, -2)) / math.sqrt(hd)  # (B, Hkv, G, Sq, Sk)
    if allowed is not None:
        scores = scores.masked_fill(~allowed[:, None, None], MASKED)
    out = torch.matmul(scores.softmax(-1), v[:, :, None])  # (B, Hkv, G, Sq, hd)
    return out.reshape(B, Hq, Sq, hd).transpose(1, 2).reshape(B, Sq, Hq * hd)


class ViTLayer(nn.Module):
    """SigLIP encoder layer: pre-LayerNorm, full MHA with biases, GELU-tanh MLP with biases."""

    def __init__(self, width: int, heads: int, mlp_dim: int):
        super().__init__()
        self.heads = heads
        self.ln1 = nn.LayerNorm(width, eps=1e-6)
        self.qkv = nn.Linear(width, 3 * width)
        self.out = nn.Linear(width, width)
        self.ln2 = nn.LayerNorm(width, eps=1e-6)
        self.fc1 = nn.Linear(width, mlp_dim)
        self.fc2 = nn.Linear(mlp_dim, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, S, W = x.shape
        q, k, v = self.qkv(self.ln1(x)).reshape(B, S, 3, self.heads, W // self.heads).permute(2, 0, 3, 1, 4)
        x = x + self.out(attend(q, k, v, None))  # q, k, v (B, heads, S, hd)
        return x + self.fc2(F.gelu(self.fc1(self.ln2(x)), approximate="tanh"))


class VisionTower(nn.Module):
    """SigLIP-style ViT: patchify -> learned positions -> encoder -> post-LN. (N, 3, S, S) -> (N, T, vit_width)."""

    def __init__(self, cfg: KinRTConfig):
        super().__init__()
        self.patch = nn.Conv2d(3, cfg.vit_width, cfg.patch_size, stride=cfg.patch_size)
        self.positions = nn.Parameter(torch.zeros(cfg.tokens_per_image, cfg.vit_width))
        self.layers = nn.ModuleList(ViTLayer(cfg.vit_width, cfg.vit_heads, cfg.vit_mlp_dim) for _ in range(cfg.vit_depth))
        self.post_ln = nn.LayerNorm(cfg.vit_width, eps=1e-6)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = self.patch(images).flatten(2).transpose(1, 2) + self.positions  # (N, T, vit_width)
        for layer in self.layers:
            x = layer(x)
        return self.post_ln(x)


class Attention(nn.Module):
    """One stream's q/k/v/o projections; the attention itself runs over both streams' keys."""

    def __init__(self, width: int, cfg: KinRTConfig):
        super().__init__()
        self.cfg = cfg
        self.q = nn.Linear(width, cfg.num_heads * cfg.head_dim, bias=False)
        self.k = nn.Linear(width, cfg.num_kv_heads * cfg.head_dim, bias=False)
        self.v = nn.Linear(width, cfg.num_kv_heads * cfg.head_dim, bias=False)
        self.o = nn.Linear(cfg.num_heads * cfg.head_dim, width, bias=False)

    def qkv(self, x: torch.Tensor, positions: torch.Tensor):
        """x (B, S, width) -> q (B, Hq, S, hd), k and v (B, Hkv, S, hd), RoPE applied to q and k."""
        c = self.cfg
        q = self.q(x).unflatten(-1, (c.num_heads, c.head_dim)).transpose(1, 2)
        k = self.k(x).unflatten(-1, (c.num_kv_heads, c.head_dim)).transpose(1, 2)
        v = self.v(x).unflatten(-1, (c.num_kv_heads, c.head_dim)).transpose(1, 2)
        return rope(q, positions, c.rope_theta), rope(k, positions, c.rope_theta), v


class PrefixLayer(nn.Module):
    """Gemma decoder layer of the prefix stream; returns its K/V for the action expert."""

    def __init__(self, cfg: KinRTConfig):
        super().__init__()
        self.input_norm = RMSNorm(cfg.width)
        self.attn = Attention(cfg.width, cfg)
        self.post_attn_norm = RMSNorm(cfg.width)
        self.mlp = GeGLU(cfg.width, cfg.mlp_dim)

    def forward(self, x, positions, allowed):
        q, k, v = self.attn.qkv(self.input_norm(x), positions)
        x = x + self.attn.o(attend(q, k, v, allowed))
        x = x + self.mlp(self.post_attn_norm(x))
        return x, k, v


class ExpertLayer(nn.Module):
    """Action-expert layer: adaRMS-conditioned, attends to the cached prefix K/V and to the whole chunk."""

    def __init__(self, cfg: KinRTConfig):
        super().__init__()
        # pi0.5: adaRMS on the time condition; pi0: plain RMSNorm (time enters through action_time_mlp instead)
        norm = (
            (lambda: AdaRMSNorm(cfg.expert_width, cfg.expert_width)) if cfg.architecture == "pi05" else (lambda: RMSNorm(cfg.expert_width))
        )
        self.input_norm = norm()
        self.attn = Attention(cfg.expert_width, cfg)
        self.post_attn_norm = norm()
        self.ffn = MoEFFN(cfg.expert_width, cfg.expert_mlp_dim, cfg.num_experts)

    def modulation(self, cond: torch.Tensor) -> torch.Tensor:
        # cond (B, [S,] W) -> (B, [S,] 2, 3, W)
        return torch.stack([self.input_norm.modulation(cond), self.post_attn_norm.modulation(cond)], -3)

    def forward(self, x, positions, prefix_k, prefix_v, allowed, mod, ffn):
        # mod (B, 2, 3, W) or per token (B, S, 2, 3, W): [attention, ffn] x [gain, shift, gate], or its six pieces,
        # or None (pi0: no modulation, gates 1); ffn on (B, S, W)
        if mod is None:
            return self.forward_kv(x, positions, prefix_k, prefix_v, allowed, ffn)[0]
        if isinstance(mod, torch.Tensor):
            mod = mod[:, None] if mod.dim() == 4 else mod  # one modulation for every token
            attn_mod, ffn_mod = mod[:, :, 0], mod[:, :, 1]
        else:  # six pieces (B, 1 | S, W): attention gain, shift, gate, then the FFN's
            attn_mod, ffn_mod = mod[:3], mod[3:]
        q, k, v = self.attn.qkv(self.input_norm(x, attn_mod), positions)
        k, v = torch.cat([prefix_k, k], 2), torch.cat([prefix_v, v], 2)  # (B, Hkv, P + H, hd)
        x = x + self.attn.o(attend(q, k, v, allowed)) * piece(attn_mod, 2)
        return x + ffn(self.post_attn_norm(x, ffn_mod)) * piece(ffn_mod, 2)

    def forward_kv(self, x, positions, prefix_k, prefix_v, allowed, ffn):
        """pi0's unmodulated layer; also returns the layer's own K/V (B, Hkv, S, hd), which the state token leaves."""
        q, k, v = self.attn.qkv(self.input_norm(x), positions)
        keys, values = torch.cat([prefix_k, k], 2), torch.cat([prefix_v, v], 2)
        x = x + self.attn.o(attend(q, keys, values, allowed))
        return x + ffn(self.post_attn_norm(x)), k, v


def sinusoidal_embedding(t: torch.Tensor, dim: int, min_period: float, max_period: float) -> torch.Tensor:
    """pi0.5 time embedding: [sin, cos] of t over geometrically spaced periods. t (B,) or per token (B, S) -> (..., dim)."""
    fraction = torch.linspace(0.0, 1.0, dim // 2, dtype=torch.float64, device=t.device)
    period = min_period * (max_period / min_period) ** fraction
    angles = t.to(torch.float64)[..., None] * (2 * math.pi / period)
    return torch.cat([angles.sin(), angles.cos()], -1).to(torch.float32)


class Router(nn.Module):
    """Global router on the pooled prefix: linear (paper) or Dense+Dense (public code)."""

    def __init__(self, cfg: KinRTConfig):
        super().__init__()
        if cfg.router_type == "linear":
            self.net = nn.Linear(cfg.width, cfg.num_experts, bias=False)
        else:
            self.net = nn.Sequential(nn.Linear(cfg.width, cfg.router_hidden), nn.Linear(cfg.router_hidden, cfg.num_experts, bias=False))

    def forward(self, pooled: torch.Tensor) -> torch.Tensor:
        return self.net(pooled.float())  # logits (B, N), fp32 as in the public code


class KinRTPolicy(nn.Module):
    def __init__(self, cfg: KinRTConfig):
        super().__init__()
        self.cfg = cfg
        self.vision = VisionTower(cfg)
        self.projector = nn.Linear(cfg.vit_width, cfg.width)
        self.embed = nn.Embedding(cfg.vocab_size, cfg.width)
        self.pi0 = cfg.architecture == "pi0"
        if cfg.state_mode == "linear":  # one state token: in the prefix (pi0.5 here) or first in the suffix (pi0)
            self.state_proj = nn.Linear(cfg.action_dim, cfg.expert_width if self.pi0 else cfg.width)
        self.prefix_layers = nn.ModuleList(PrefixLayer(cfg) for _ in range(cfg.depth))
        self.prefix_norm = RMSNorm(cfg.width)
        self.router = Router(cfg) if cfg.num_experts > 0 else None
        self.expert_layers = nn.ModuleList(ExpertLayer(cfg) for _ in range(cfg.depth))
        self.expert_norm = RMSNorm(cfg.expert_width) if self.pi0 else AdaRMSNorm(cfg.expert_width, cfg.expert_width)
        self.action_in_proj = nn.Linear(cfg.action_dim, cfg.expert_width)
        self.action_out_proj = nn.Linear(cfg.expert_width, cfg.action_dim)
        if self.pi0:  # pi0 mixes each action token with the time embedding; pi0.5 turns time into adaRMS modulations
            self.action_time_mlp_in = nn.Linear(2 * cfg.expert_width, cfg.expert_width)
            self.action_time_mlp_out = nn.Linear(cfg.expert_width, cfg.expert_width)
        else:
            self.time_mlp_in = nn.Linear(cfg.expert_width, cfg.expert_width)
            self.time_mlp_out = nn.Linear(cfg.expert_width, cfg.expert_width)

    # ---------------------------------------------------------------- prefix
    def embed_prefix(self, images, image_masks, tokens, token_mask, state=None):
        """images (B, C, 3, S, S) in [-1, 1]; image_masks (B, C); tokens/token_mask (B, L) -> (B, P, W), (B, P)."""
        B, C = images.shape[:2]
        img = self.projector(self.vision(images.flatten(0, 1)))  # (B*C, T, W)
        T = img.shape[1]
        parts = [img.reshape(B, C * T, -1), self.embed(tokens) * math.sqrt(self.cfg.width)]
        masks = [image_masks[:, :, None].expand(B, C, T).reshape(B, C * T), token_mask]
        if self.cfg.prefix_state_token:
            parts.append(self.state_proj(state)[:, None])
            masks.append(torch.ones(B, 1, dtype=torch.bool, device=images.device))
        return torch.cat(parts, 1), torch.cat(masks, 1)

    def encode_prefix(self, x, mask):
        """Bidirectional prefix pass. -> final-normed output (B, P, W), K and V (L, B, Hkv, P, hd)."""
        positions = torch.cumsum(mask.long(), 1) - 1
        allowed = mask[:, None, :].expand(-1, mask.shape[1], -1)  # every query sees the valid prefix
        ks, vs = [], []
        for layer in self.prefix_layers:
            x, k, v = layer(x, positions, allowed)
            ks.append(k)
            vs.append(v)
        return self.prefix_norm(x), torch.stack(ks), torch.stack(vs)

    def route(self, prefix_out, mask, noise: torch.Tensor | None = None, detach: bool = False, straight_through: bool = False):
        """Masked mean pool -> logits -> softmax((g + noise) / tau) -> top-K weights (B, N), renormalized.

        ``straight_through`` (implicit-routing baseline): the weights keep their forward value (so the
        top-1 folding stays exact) but pass the action loss's gradient to the router probabilities.
        """
        pooled = (prefix_out * mask[..., None]).sum(1) / mask.sum(1, keepdim=True).clamp(min=1)
        logits = self.router(pooled.detach() if detach else pooled)
        if noise is not None:
            logits = logits + noise
        probs = (logits / self.cfg.router_temperature).softmax(-1)
        top_w, top_i = probs.topk(self.cfg.top_k, dim=-1)
        weights = torch.zeros_like(probs).scatter(1, top_i, top_w / top_w.sum(-1, keepdim=True))
        if straight_through:
            weights = weights + (probs - probs.detach()) * (weights > 0)
        return logits, probs, weights

    # ---------------------------------------------------------------- action expert
    def time_condition(self, t: torch.Tensor) -> torch.Tensor:
        c = self.cfg
        emb = sinusoidal_embedding(t, c.expert_width, c.time_min_period, c.time_max_period)
        return F.silu(self.time_mlp_out(F.silu(self.time_mlp_in(emb))))  # (B, [S,] W)

    def modulations(self, t: torch.Tensor):
        """All time-dependent constants of one step: per-layer (B, L, 2, 3, W) and final (B, 3, W);
        pi0: the time half of action_time_mlp_in, folded to a bias (B, W) (its input is [action token, time]).
        ``t`` per token (B, S) (training-time RTC) gives the same with a token axis: (B, L, S, 2, 3, W), (B, S, 3, W), (B, S, W)."""
        if self.pi0:
            c, W = self.cfg, self.cfg.expert_width
            time = sinusoidal_embedding(t, W, c.time_min_period, c.time_max_period)
            return F.linear(time, self.action_time_mlp_in.weight[:, W:], self.action_time_mlp_in.bias)
        cond = self.time_condition(t)
        return torch.stack([layer.modulation(cond) for layer in self.expert_layers], 1), self.expert_norm.modulation(cond)

    def suffix_geometry(self, prefix_mask):
        """Suffix positions continue after the valid prefix; actions see the valid prefix and the whole chunk.
        (pi0's state token is already the cache's last entry: see `state_cache`.)"""
        B, P = prefix_mask.shape
        H = self.cfg.horizon
        positions = prefix_mask.long().sum(1, keepdim=True) + torch.arange(H, device=prefix_mask.device)  # (B, H)
        allowed = torch.cat([prefix_mask[:, None, :].expand(B, H, P), torch.ones(B, H, H, dtype=torch.bool, device=prefix_mask.device)], 2)
        return positions, allowed  # (B, H), (B, H, P + H)

    def state_cache(self, k, v, mask, state, ffns):
        """pi0: run the state token (first in the suffix) through the expert layers and append its K/V to the cache.
        It sees the valid prefix and itself, never the actions, so what it leaves is the same at every step."""
        B = mask.shape[0]
        positions = mask.long().sum(1, keepdim=True)  # right after the valid prefix
        allowed = torch.cat([mask, torch.ones(B, 1, dtype=torch.bool, device=mask.device)], 1)[:, None]  # (B, 1, P + 1)
        h, ks, vs = self.state_proj(state)[:, None], [], []
        for i, layer in enumerate(self.expert_layers):
            h, ki, vi = layer.forward_kv(h, positions, k[i], v[i], allowed, ffns[i])
            ks.append(torch.cat([k[i], ki], 2))
            vs.append(torch.cat([v[i], vi], 2))
        return torch.stack(ks), torch.stack(vs), allowed[:, 0]

    def velocity(self, x_t, prefix_k, prefix_v, positions, allowed, mods, ffns):
        """One flow-matching velocity evaluation. x_t (B, H, D); ffns: one callable per layer."""
        if self.pi0:  # mods: the step's folded time bias (B, W); the action half of action_time_mlp_in stays a matmul
            W = self.cfg.expert_width
            mixed = F.linear(self.action_in_proj(x_t), self.action_time_mlp_in.weight[:, :W]) + (mods if mods.dim() == 3 else mods[:, None])
            h = self.action_time_mlp_out(F.silu(mixed))
            for i, layer in enumerate(self.expert_layers):
                h = layer(h, positions, prefix_k[i], prefix_v[i], allowed, None, ffns[i])
            return self.action_out_proj(self.expert_norm(h))
        layer_mods, final_mod = mods
        h = self.action_in_proj(x_t)
        for i, layer in enumerate(self.expert_layers):
            mod = layer_mods[:, i] if isinstance(layer_mods, torch.Tensor) else layer_mods[i]  # table or per-layer pieces
            h = layer(h, positions, prefix_k[i], prefix_v[i], allowed, mod, ffns[i])
        return self.action_out_proj(self.expert_norm(h, final_mod))

    def moe_ffns(self, expert_weights):
        return [lambda z, ffn=layer.ffn: ffn(z, expert_weights) for layer in self.expert_layers]

    # ---------------------------------------------------------------- end to end
    def prefix(self, images, image_masks, tokens, token_mask, state=None, router_noise=None, detach_router=False, straight_through=False):
        x, mask = self.embed_prefix(images, image_masks, tokens, token_mask, state)
        out, k, v = self.encode_prefix(x, mask)
        routing = self.route(out, mask, router_noise, detach_router, straight_through) if self.router is not None else None
        if self.pi0:  # the state token's K/V join the cache (with the routed expert's FFN)
            k, v, mask = self.state_cache(k, v, mask, state, self.moe_ffns(routing[2] if routing is not None else None))
        return k, v, mask, routing

    def committed(self, delay: torch.Tensor | None, batch: int) -> torch.Tensor | None:
        """(B, H, 1) bool: the first ``delay`` (B,) actions of each chunk, already committed to the robot (RTC)."""
        if delay is None:
            return None
        return (torch.arange(self.cfg.horizon, device=delay.device)[None] < delay.reshape(batch, 1))[..., None]

    def step_modulations(self, t: float, batch: int, committed: torch.Tensor | None):
        """The time constants of one Euler step at time ``t``; per token when the model was trained with prefix
        conditioning and some actions are committed (those sit at time 0, clean)."""
        t = torch.full((batch,), t)
        if committed is None or not self.cfg.rtc_max_delay:
            return self.modulations(t)
        return self.modulations(torch.where(committed[..., 0], 0.0, t[:, None]))

    @staticmethod
    def fix_committed(x, t: float, noise, action_prefix, committed, prefix_conditioned: bool):
        """x_t with its committed actions put back: clean (prefix conditioning, time 0) or noised to the step's time
        (inpainting, RTC's guidance-free baseline for models not trained that way)."""
        if committed is None:
            return x
        known = action_prefix if prefix_conditioned else t * noise + (1.0 - t) * action_prefix
        return torch.where(committed, known, x)

    @torch.no_grad()
    def sample_actions(
        self,
        obs: dict,
        noise: torch.Tensor,
        steps: int,
        force_expert: int | None = None,
        trajectory: bool = False,
        action_prefix: torch.Tensor | None = None,
        delay: torch.Tensor | None = None,
    ):
        """Euler integration from t=1 (noise) to t=0 (normalized actions). The reference for export parity.
        ``action_prefix`` (B, H, D) normalized and ``delay`` (B,): the first ``delay`` actions are committed (RTC)."""
        k, v, mask, routing = self.prefix(**obs)  # pi0: the state token's K/V made with the routed expert, even if forced
        return self.denoise(k, v, mask, routing, noise, steps, force_expert, trajectory, action_prefix, delay), routing

    @torch.no_grad()
    def denoise(self, k, v, mask, routing, noise, steps: int, force_expert=None, trajectory=False, action_prefix=None, delay=None):
        """sample_actions after the prefix: from its K/V, mask and routing (computed once for several denoisings)."""
        weights = None
        if routing is not None:
            weights = routing[2]
            if force_expert is not None:
                weights = F.one_hot(torch.full((noise.shape[0],), force_expert), self.cfg.num_experts).float()
        positions, allowed = self.suffix_geometry(mask)
        return self.euler(noise, k, v, positions, allowed, self.moe_ffns(weights), steps, trajectory, action_prefix, delay)

    def euler(self, noise, k, v, positions, allowed, ffns, steps: int, trajectory=False, action_prefix=None, delay=None):
        """The Euler loop from t=1 to t=0 with any FFNs, the committed actions put back at every step (RTC)."""
        B, trained = noise.shape[0], bool(self.cfg.rtc_max_delay)
        committed = self.committed(delay, B)
        x, dt, xs = noise, -1.0 / steps, [noise]
        for i in range(steps):
            t = 1.0 - i / steps
            x = self.fix_committed(x, t, noise, action_prefix, committed, trained)
            x = x + dt * self.velocity(x, k, v, positions, allowed, self.step_modulations(t, B, committed), ffns)
            xs.append(x)
        xs[-1] = x = self.fix_committed(x, 0.0, noise, action_prefix, committed, trained)  # at t = 0: the clean committed actions
        return torch.stack(xs, 1) if trajectory else x

    def loss(
        self,
        obs: dict,
        actions: torch.Tensor,
        noise: torch.Tensor,
        t: torch.Tensor,
        router_noise=None,
        implicit_routing=False,
        delay=None,
    ):
        """Flow-matching loss: x_t = t*noise + (1-t)*a, target noise - a. Returns (loss, routing).

        KinRT (default): the router reads the prefix through a stop-gradient and is trained by its own
        supervised loss. ``implicit_routing``: no stop-gradient, the router learns from the action loss only.
        ``delay`` (B,): training-time RTC, the first ``delay`` actions given clean at time 0 and left out of the loss.
        """
        k, v, mask, routing = self.prefix(
            **obs, router_noise=router_noise, detach_router=not implicit_routing, straight_through=implicit_routing
        )
        committed = self.committed(delay, actions.shape[0])
        tt = t[:, None, None] if committed is None else torch.where(committed, 0.0, t[:, None, None])  # (B, 1 | H, 1)
        x_t = tt * noise + (1 - tt) * actions
        positions, allowed = self.suffix_geometry(mask)
        ffns = self.moe_ffns(routing[2] if routing else None)
        pred = self.velocity(x_t, k, v, positions, allowed, self.modulations(t if committed is None else tt[..., 0]), ffns)
        if committed is None:
            return F.mse_loss(pred, noise - actions), routing
        free = (~committed).to(pred.dtype)  # (B, H, 1)
        squared = (pred - (noise - actions)).pow(2) * free
        return squared.sum() / (free.sum() * pred.shape[-1]).clamp(min=1.0), routing


def init_weights(model: nn.Module, seed: int) -> None:
    """Random weights at activation-preserving scale (std fan_in^-0.5), norms near identity but not exactly.

    Non-trivial on purpose: a random checkpoint must make a wrong export look wrong.
    """
    gen = torch.Generator().manual_seed(seed)
    layer_norm_weights = {id(m.weight) for m in model.modules() if isinstance(m, nn.LayerNorm)}
    with torch.no_grad():
        for name, p in model.named_parameters():
            if id(p) in layer_norm_weights:  # LayerNorm scales multiply directly (RMSNorm uses 1 + w)
                p.copy_(1.0 + torch.randn(p.shape, generator=gen) * 0.1)
                continue
            if p.ndim >= 2:
                fan_in = p[0].numel() if not name.startswith("embed") else p.shape[1]
                p.copy_(torch.randn(p.shape, generator=gen) * fan_in**-0.5)
            elif name.endswith("bias"):
                p.copy_(torch.randn(p.shape, generator=gen) * 0.02)
            else:  # norm weights / positions
                p.copy_(torch.randn(p.shape, generator=gen) * 0.1)


def init_for_training(model: KinRTPolicy, seed: int) -> None:
    """The init training starts from (DiT / GPT-2 habits), not the export tests' deliberately rough one.

    Linear and conv weights ~ N(0, fan_in^-1), residual output projections scaled by 1/sqrt(2 * depth),
    biases zero, norms the identity, and adaLN-Zero: every AdaRMS modulation starts at zero, so each
    action-expert layer begins as the identity and the chunk head as a plain linear readout.
    """
    gen = torch.Generator().manual_seed(seed)
    depth = max(model.cfg.depth, model.cfg.vit_depth)
    residual_out = [p for layer in model.vision.layers for p in (layer.out.weight, layer.fc2.weight)]
    residual_out += [layer.attn.o.weight for layer in [*model.prefix_layers, *model.expert_layers]]
    residual_out += [layer.mlp.down.weight for layer in model.prefix_layers]
    residual_out += [ffn.down.weight for layer in model.expert_layers for ffn in [layer.ffn.shared, *layer.ffn.experts]]
    residual_out = {id(p) for p in residual_out}
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, (nn.Linear, nn.Conv2d)):
                w = module.weight
                std = w[0].numel() ** -0.5 * ((2 * depth) ** -0.5 if id(w) in residual_out else 1.0)
                w.copy_(torch.randn(w.shape, generator=gen) * std)
                if module.bias is not None:
                    module.bias.zero_()
            elif isinstance(module, nn.LayerNorm):
                module.weight.fill_(1.0)
                module.bias.zero_()
            elif isinstance(module, RMSNorm):
                module.weight.zero_()  # scale 1 + w
            elif isinstance(module, nn.Embedding):
                module.weight.copy_(torch.randn(module.weight.shape, generator=gen) * module.weight.shape[1] ** -0.5)
        for module in model.modules():
            if isinstance(module, AdaRMSNorm):
                module.dense.weight.zero_()
                module.dense.bias.zero_()
        model.vision.positions.copy_(torch.randn(model.vision.positions.shape, generator=gen) * 0.02)
