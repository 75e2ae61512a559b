"""torch eager as a `kinrt-edge bench` backend: the checkpoint's own modules, run as a torch user would.

Same observation transforms, noise and stage boundaries as `kinrt_edge.runtime.Policy`, so the
per-stage figures compare like with like. The denoising loop is the training code's Euler loop
(`KinRTPolicy.velocity`, time conditioning recomputed each step) with the chosen expert called
directly: 0.5 * shared(x) + 0.5 * expert(x), the work the exported expert graph does, without the
training FFN's per-row dispatch bookkeeping (which only makes eager slower at batch 1).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from export.checkpoint import Checkpoint, load_checkpoint
from kinrt_edge.core import transforms
from kinrt_edge.core.errors import ObservationError
from kinrt_edge.runtime.policy import PolicyOutput, stage_timings


class TorchPolicy:
    def __init__(self, checkpoint: str | Path | Checkpoint, steps: int, threads: int | None = None):
        if threads:
            torch.set_num_threads(threads)
        self.ckpt = checkpoint if isinstance(checkpoint, Checkpoint) else load_checkpoint(checkpoint)
        self.model = self.ckpt.model.eval()
        self.cfg = self.ckpt.config
        self.steps = steps
        self.transform = self.ckpt.transform()

    @property
    def max_delay(self) -> int:
        """Committed actions infer() takes (real-time chunking), as the bundle exported from this checkpoint does."""
        return self.cfg.rtc_max_delay or self.cfg.horizon - 1

    def _ffns(self, expert: int | None) -> list:
        if self.model.router is None:
            return [layer.ffn.shared for layer in self.model.expert_layers]
        # 0.5 * shared + 0.5 * expert: MoEFFN with the renormalized top-1 weight (= 1) on `expert`
        return [lambda z, f=layer.ffn: 0.5 * f.shared(z) + 0.5 * f.experts[expert](z) for layer in self.model.expert_layers]

    @torch.inference_mode()
    def infer(
        self,
        images: dict[str, np.ndarray],
        prompt: str,
        state: np.ndarray,
        seed: int | None = None,
        expert: int | None = None,
        committed: np.ndarray | None = None,
    ) -> PolicyOutput:
        cfg, model, clock = self.cfg, self.model, time.perf_counter
        t0 = clock()
        state = transforms.check_state(state, self.transform.action_dim)  # the robot's joints
        feed = self.transform.prefix_inputs(images, prompt, state)
        obs = {k: torch.from_numpy(v)[None] for k, v in feed.items()}  # batch of one
        noise = np.random.default_rng(seed).standard_normal((cfg.horizon, cfg.action_dim)).astype(np.float32)
        x = torch.from_numpy(noise)[None]  # (1, H, D)
        d = 0 if committed is None else len(committed)
        if not 0 <= d <= self.max_delay:
            raise ObservationError(f"{d} committed actions, this model takes at most {self.max_delay}")
        rtc = {}  # the same committed prefix the bundle's graphs are fed
        if d:
            rtc = dict(
                action_prefix=torch.from_numpy(self.transform.action_prefix(committed, state, cfg.horizon))[None], delay=torch.tensor([d])
            )
        t1 = clock()
        k, v, mask, routing = model.prefix(**obs)
        t2 = clock()
        probs = routing[1][0] if routing is not None else torch.ones(1)
        chosen = int(probs.argmax()) if expert is None else int(expert)
        if not 0 <= chosen < len(probs):
            raise ObservationError(f"expert {chosen} does not exist; this checkpoint has {len(probs)} experts")
        ffns = self._ffns(chosen)
        positions, allowed = model.suffix_geometry(mask)
        t3 = clock()
        x = model.euler(x, k, v, positions, allowed, ffns, self.steps, **rtc)  # the training code's loop, RTC included
        t4 = clock()
        normalized = x[0].numpy()
        actions = self.transform.joint_targets(normalized, state)
        t5 = clock()
        timings = stage_timings((t0, t1, t2, t3, t4, t5), self.steps)
        return PolicyOutput(actions=actions, normalized_actions=normalized, expert=chosen, router_probs=probs.numpy(), timings_ms=timings)
