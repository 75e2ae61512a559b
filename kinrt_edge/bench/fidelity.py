"""How close one backend's chunks are to a reference's on the same observations and noise."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from kinrt_edge.bench.observations import Observation
from kinrt_edge.core.transforms import NormStats


def compare(policy, outputs: list, ref_outputs: list, observations: Callable[[int], Observation], action_stats: NormStats) -> dict:
    """Max abs error of normalized actions and in % of the action range (q99 - q01); router agreement.

    `outputs[i]` / `ref_outputs[i]` are both backends' chunks for observation i. Errors are taken
    on the reference's expert: where the routers disagree, `policy` is rerun forced to it, so the
    action error measures numerics and the agreement measures routing. NaN in any chunk makes the
    error figures NaN, and NaN router probabilities count as disagreement.
    """
    action_range = (action_stats.q99 - action_stats.q01).astype(np.float64)
    errors_norm, errors_pct, agree = [0.0], [0.0], 0
    for i, (mine, theirs) in enumerate(zip(outputs, ref_outputs)):
        # argmax of NaN probabilities is 0 on both sides: that is no agreement
        finite_routing = np.isfinite(mine.router_probs).all() and np.isfinite(theirs.router_probs).all()
        if mine.expert == theirs.expert and finite_routing:
            agree += 1
        else:
            o = observations(i)
            mine = policy.infer(o.images, o.prompt, o.state, seed=o.seed, expert=theirs.expert)
        diff = np.abs(mine.actions.astype(np.float64) - theirs.actions)
        errors_norm.append(float(np.abs(mine.normalized_actions - theirs.normalized_actions).max()))
        errors_pct.append(float((diff / action_range).max() * 100.0))
    n = len(outputs)
    # np.max, not max(): a NaN anywhere makes the figure NaN (Python's max(0.0, nan) is 0.0), so no gate passes it
    return {
        "samples": n,
        "max_abs_err": float(np.max(errors_norm)),
        "max_abs_err_pct_range": float(np.max(errors_pct)),
        "router_agreement": agree / n,
    }


def outputs_of(policy, count: int, observations: Callable[[int], Observation]) -> list:
    """The policy's chunks on observations 0..count-1, each with its own seeded noise."""
    return [policy.infer(o.images, o.prompt, o.state, seed=o.seed) for o in map(observations, range(count))]


def run_and_compare(policy, reference, count: int, observations: Callable[[int], Observation], action_stats: NormStats) -> dict:
    """Both policies on observations 0..count-1, then `compare`."""
    return compare(policy, outputs_of(policy, count, observations), outputs_of(reference, count, observations), observations, action_stats)
