"""`kinrt-edge fuse-bundle BUNDLE`: give a bundle exported without the kernel fusions (`--no-fuse`, or by a kinrt-edge
from before them) the graphs this exporter writes, without its checkpoint.

export.fusions rewrites graphs as traced, so it applies to the bundle's own graphs as well as to a fresh trace: each
graph is fused, written again (the data files laid out anew: folding makes new constants) and checked against the
graph it replaces on seeded observations, every expert through its own graph, at d = 0 and at the largest delay;
the manifest keeps its contract (config, names, statistics, tokenizer: the graphs compute the same function) and
records the check. A merged expert graph is rebuilt from the fused expert graphs. The bundle is rebuilt beside
itself and swapped in only when everything passed.
"""

from __future__ import annotations

import gc
from dataclasses import replace
from pathlib import Path

import numpy as np
import onnx_ir as ir
import onnxruntime as ort

from export import bundle_writer, fusions, tokenizer_file
from export.merged_experts import add_merged_experts
from kinrt_edge.bench.observations import observation
from kinrt_edge.core.errors import ExportError
from kinrt_edge.core.graph_io import CACHE_INPUTS, EXPERT_OUTPUTS, LEGACY_EXPERT_INPUTS, PREFIX_OUTPUTS, expert_feed
from kinrt_edge.core.manifest import Manifest, write_manifest
from kinrt_edge.core.paligemma_tokenizer import PaliGemmaTokenizer
from kinrt_edge.runtime.bundle import load_bundle
from kinrt_edge.runtime.policy import session_options

TOLERANCE = 1e-4  # the export's fp32 parity tolerance: fused kernels sum in another order
SAMPLES = 4


def _fused(path: Path) -> tuple[ir.Model, dict[str, int]]:
    model = ir.load(path)
    return model, fusions.fuse(model)


def _max_diff(before: Manifest, after: Manifest, samples: int) -> dict:
    """Largest absolute difference of the prefix graph's outputs and of every expert's actions, new against old,
    on ``samples`` seeded observations (the old prefix's outputs feed both experts: each graph is checked alone)."""
    opts = session_options(1)
    session = lambda m, spec: ort.InferenceSession(str(m.path(spec.file)), opts, providers=["CPUExecutionProvider"])  # noqa: E731
    old_prefix, new_prefix = session(before, before.prefix), session(after, after.prefix)
    transform, horizon, dim = before.transform(), before.horizon, before.action_dim
    delays = sorted({0, before.rtc["max_delay"] if before.rtc else 0})
    legacy = before.rtc is None
    feeds, prefix_diff = [], 0.0
    for i in range(samples):
        o = observation(i, before.camera_names, transform.state_stats, base_seed=7)
        feed = transform.prefix_inputs(o.images, o.prompt, o.state)
        old = dict(zip(PREFIX_OUTPUTS, old_prefix.run(list(PREFIX_OUTPUTS), feed)))
        new = dict(zip(PREFIX_OUTPUTS, new_prefix.run(list(PREFIX_OUTPUTS), feed)))
        prefix_diff = max(prefix_diff, *(float(np.abs(np.asarray(old[n], np.float64) - new[n]).max()) for n in PREFIX_OUTPUTS))
        rng = np.random.default_rng(i)
        noise, committed = rng.standard_normal((horizon, dim)).astype(np.float32), rng.uniform(-1, 1, (horizon, dim)).astype(np.float32)
        for d in delays:
            ex = expert_feed(noise, *(old[n] for n in CACHE_INPUTS), committed, d)
            feeds.append({k: ex[k] for k in LEGACY_EXPERT_INPUTS} if legacy else ex)
    del old_prefix, new_prefix
    expert_diff = []
    for old_spec, new_spec in zip(before.experts, after.experts):
        old, new = session(before, old_spec), session(after, new_spec)
        expert_diff.append(
            max(float(np.abs(old.run(list(EXPERT_OUTPUTS), f)[0] - new.run(list(EXPERT_OUTPUTS), f)[0]).max()) for f in feeds)
        )
        del old, new
        gc.collect()
    return {"prefix_max_abs_diff": prefix_diff, "expert_max_abs_diff": expert_diff, "samples": samples, "delays": delays}


def fuse_bundle(bundle: Path, samples: int = SAMPLES, tolerance: float = TOLERANCE) -> Manifest:
    """Fuse an fp32 bundle's graphs in place (see the module doc); returns the new manifest."""
    source = load_bundle(bundle)  # verified: what is fused is what the manifest hashed
    if source.quantization is not None:
        raise ExportError(f"{bundle} is quantized ({source.quantization}); fuse the fp32 bundle it came from, then quantize that")
    prefix, counts = _fused(source.path(source.prefix.file))
    if not any(counts.values()):
        raise ExportError(f"{bundle}: nothing to fuse (its graphs are already fused, or not of this exporter's form)")
    with bundle_writer.staged_bundle(bundle) as tmp:
        prefix_spec = bundle_writer.graph_spec(prefix, source.prefix.file)
        bundle_writer.write_graph(prefix, tmp, Path(source.prefix.file).stem)
        del prefix
        gc.collect()
        expert_counts = {}

        def build(k: int) -> ir.Model:
            model, expert_counts[k] = _fused(source.path(source.experts[k].file))
            return model

        sharing = bundle_writer.write_expert_graphs(build, len(source.experts), tmp)
        if isinstance(source.tokenizer, PaliGemmaTokenizer):
            tokenizer_file.copy_into(source.tokenizer, source.path(source.tokenizer.file), tmp)
        if (prefix_spec.inputs, prefix_spec.outputs) != (source.prefix.inputs, source.prefix.outputs):
            raise ExportError("internal: fusing changed the prefix graph's inputs/outputs; the bundle is left as it was")
        # the expert graphs keep their files and IO (Policy checks every session against its spec when it loads)
        fused = replace(source, prefix=prefix_spec, weight_sharing=sharing, merged_experts=None, root=tmp)
        diff = _max_diff(source, fused, samples)
        worst = max(diff["prefix_max_abs_diff"], *diff["expert_max_abs_diff"])
        if not worst <= tolerance:  # `not <=`: NaN fails
            raise ExportError(
                f"the fused graphs differ from the bundle's by {worst:.3g} (tolerance {tolerance:g}); the bundle is left as it was"
            )
        record = {**diff, "tolerance": tolerance, "fusions": {"prefix": counts, "expert_0": expert_counts.get(0, {})}}
        fused = replace(fused, parity={**source.parity, "fused_against_previous_graphs": record})
        if source.merged_experts is not None:
            fused = add_merged_experts(tmp, fused)
        written = write_manifest(tmp, fused)
    return replace(written, root=Path(bundle))
