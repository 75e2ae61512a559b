"""`kinrt-edge export ckpt.pt -o bundle/`: checkpoint -> prefix graph + one graph per expert, parity-checked.

The bundle is built in a temporary folder beside the target and moved into place only
after parity passed and the manifest is written, so a failed export never leaves a
half-written bundle and never destroys the previous one.

Memory, for full-size models: each graph is written as soon as it is traced, tensor by
tensor, and expert k's graph is built only while it is written; parity computes every
torch reference first and frees the torch weights (``release_model``) before ONNX Runtime
loads the graphs one at a time. The peak is the float32 torch model plus one traced graph.
"""

from __future__ import annotations

import gc
import logging
import warnings
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import onnx_ir as ir
import onnxscript.optimizer
import onnxscript.rewriter
import torch
from onnx_ir.passes import common as common_passes

from export import bundle_writer, fusions, tokenizer_file
from export.checkpoint import Checkpoint, join_problems, load_checkpoint
from export.graphs import ExpertGraph, FoldedFFN, PrefixGraph
from export.merged_experts import add_merged_experts
from export.parity import check_parity, parity_samples, rtc_spec
from kinrt_edge.core.errors import ExportError
from kinrt_edge.core.graph_io import EXPERT_INPUTS, EXPERT_OUTPUTS, PREFIX_OUTPUTS, prefix_input_names
from kinrt_edge.core.manifest import CONTRACT_KEY, UNITS, Manifest, contract_digest, write_manifest
from kinrt_edge.core.units import radian_problems

FP32_TOLERANCE = 1e-4
# Fold only small constants: big weights must stay separate initializers (shared halves, dedup).
FOLD_LIMIT = 1024


# onnxscript's default rewrite rules but SlicesSplit: its matcher walks the whole graph for every node it tries
# (quadratic: 11 s at 4 unrolled layers, tens of minutes for a full-size expert graph) and these graphs have no
# Slice pairs for it to merge. onnxscript 0.7.2 is pinned; its rule list has no public name.
REWRITE_RULES = [rule for rule in onnxscript.rewriter._DEFAULT_REWRITE_RULES if rule.name != "SlicesSplit"]


def optimize(model: ir.Model) -> ir.Model:
    """onnxscript.optimizer.optimize's passes (inline; twice fold + rewrite; lift, dedup, CSE) with REWRITE_RULES."""
    common_passes.InlinePass()(model)
    for _ in range(2):
        folded = onnxscript.optimizer.fold_constants(model, input_size_limit=FOLD_LIMIT, output_size_limit=FOLD_LIMIT)
        before = len(model.graph)
        model = onnxscript.rewriter.rewrite(model, REWRITE_RULES)
        if not folded.modified and len(model.graph) == before:
            break
    for cleanup in (
        common_passes.RemoveUnusedNodesPass(),
        common_passes.LiftConstantsToInitializersPass(lift_all_constants=True, size_limit=0),
        common_passes.LiftSubgraphInitializersToMainGraphPass(),
        common_passes.DeduplicateInitializersPass(),
        common_passes.CommonSubexpressionEliminationPass(),
        common_passes.OutputFixPass(),
        common_passes.NameFixPass(),
    ):
        cleanup(model)
    return model


def to_ir(module: torch.nn.Module, args: tuple, input_names: list[str], output_names: list[str]) -> ir.Model:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        logging.getLogger("torch.onnx").setLevel(logging.ERROR)
        program = torch.onnx.export(
            module, args, None, dynamo=True, optimize=False, verbose=False, input_names=input_names, output_names=output_names
        )
    model = optimize(program.model)
    for node in model.graph.all_nodes():  # stack traces per node would make the graphs several times larger
        node.metadata_props.clear()
    return model


def _swap_expert_weights(model: ir.Model, graph: ExpertGraph, expert: int) -> ir.Model:
    """Clone expert 0's graph and put expert k's folded-FFN weights in: the graphs are identical otherwise."""
    clone = model.clone()
    inits = clone.graph.initializers
    for i, layer in enumerate(graph.policy.expert_layers):
        folded = FoldedFFN(layer.ffn, expert)
        for pname in FoldedFFN.EXPERT_PARAMS:
            name = f"ffns.{i}.{pname}"
            if name not in inits:
                raise ExportError(f"internal: initializer {name} not found in the exported expert graph; cannot build expert {expert}")
            inits[name].const_value = ir.tensor(getattr(folded, pname).detach().numpy(), name=name)
    return clone


def _write_graphs(model, sample, steps: int, digest: str, tmp: Path, progress, fuse: bool) -> tuple:
    """Trace the prefix graph and expert 0's, write them and the other experts' into ``tmp``: (prefix spec, expert
    specs, sharing figures). The graphs' own copies of the weights go when this returns; the torch model's stay.
    ``fuse``: apply export.fusions to every graph (each expert's after its weights are in: folding reads them)."""
    cfg = model.cfg
    fused = fusions.fuse if fuse else (lambda m: {})
    prefix_inputs = list(prefix_input_names(cfg.state_mode))
    example = tuple(torch.from_numpy(sample.graph_inputs[n]) for n in prefix_inputs)
    prefix_graph = PrefixGraph(model).eval()
    progress("exporting the prefix graph")
    prefix_ir = to_ir(prefix_graph, example, prefix_inputs, list(PREFIX_OUTPUTS))
    fused(prefix_ir)
    prefix_ir.metadata_props[CONTRACT_KEY] = digest
    prefix_spec = bundle_writer.graph_spec(prefix_ir, "prefix.onnx")
    bundle_writer.write_graph(prefix_ir, tmp, "prefix")  # written before the next trace: one graph's copies at a time
    del prefix_ir
    gc.collect()  # the traced program and its IR are reference cycles
    with torch.no_grad():
        k, v, mask, _, _ = prefix_graph(*example)
    expert_graph = ExpertGraph(model, 0, steps).eval()
    progress(f"exporting the expert graph ({steps} Euler steps unrolled)")
    example = tuple(torch.from_numpy(a) for a in sample.expert_feed(k.numpy(), v.numpy(), mask.numpy()).values())
    expert_ir = to_ir(expert_graph, example, list(EXPERT_INPUTS), list(EXPERT_OUTPUTS))
    experts = max(cfg.num_experts, 1)
    expert_specs = tuple(bundle_writer.graph_spec(expert_ir, f"expert_{e}.onnx") for e in range(experts))  # one graph, k weights
    progress("writing the expert graphs")

    def build(e: int) -> ir.Model:
        graph = _swap_expert_weights(expert_ir, expert_graph, e) if e > 0 else expert_ir.clone() if fuse else expert_ir
        fused(graph)
        return graph

    sharing = bundle_writer.write_expert_graphs(build, experts, tmp)
    return prefix_spec, expert_specs, sharing


def resolve_units(ckpt: Checkpoint, units: str | None) -> str:
    """The units of the checkpoint's state and actions: what its metadata says (``extra["units"]``, written by whoever
    made it from a dataset that records them), else ``units`` (--units), else rad. Radians whose arm statistics reach
    beyond 2 pi are refused: such a checkpoint was trained in degrees."""
    recorded = ckpt.extra.get("units")
    for what, value in (("--units", units), ("the checkpoint's metadata units", recorded)):
        if value is not None and value not in UNITS:
            raise ExportError(f"{what} {value!r}: choose {' or '.join(UNITS)}")
    if recorded is not None and units is not None and recorded != units:
        raise ExportError(f"--units {units}, but the checkpoint's metadata says its state and actions are in {recorded}; drop --units")
    resolved = recorded or units or "rad"
    if resolved == "rad":
        problems = radian_problems(ckpt.joint_names, {"state": ckpt.state_stats, "actions": ckpt.action_stats})
        if problems:
            raise ExportError(
                f"the checkpoint's statistics cannot be radians ({'; '.join(problems[:3])}{'; ...' if len(problems) > 3 else ''}: "
                "beyond 2 pi); if it was trained in degrees (the DIYRobot's recordings), pass --units deg"
            )
    return resolved


def _start_pose(ckpt: Checkpoint) -> tuple[float, ...] | None:
    """The demonstrations' mean first state `train` recorded (the checkpoint's units); None for an imported checkpoint."""
    pose = ckpt.extra.get("start_pose")
    if pose is None:
        return None
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (len(ckpt.joint_names),) or not np.isfinite(pose).all():
        raise ExportError(f"the checkpoint's start_pose must be {len(ckpt.joint_names)} finite numbers, got shape {pose.shape}")
    return tuple(float(x) for x in pose)


def export_bundle(
    checkpoint: str | Path | Checkpoint,
    out_dir: str | Path,
    steps: int = 10,
    force: bool = False,
    parity_count: int = 4,
    seed: int = 0,
    tolerance: float = FP32_TOLERANCE,
    progress: Callable[[str], None] = lambda msg: None,
    tokenizer: str | Path | None = None,
    prompt_format: str | None = None,
    prompt_state_dim: int | None = None,
    release_model: bool = False,
    fuse: bool = True,
    merged: bool = True,
    units: str | None = None,
) -> Manifest:
    """``tokenizer``: a SentencePiece `.model` file (PaliGemma's) the bundle carries and the runtime prompts with, in
    openpi's ``prompt_format`` (default: the one the model's state_mode takes); None keeps the checkpoint's tokenizer.
    ``release_model``: free the torch model's weights once parity's torch side has run (the model cannot run after;
    always done for a checkpoint loaded here), so a full-size model and its graphs are never in memory together.
    ``fuse``: rewrite the graphs into fewer, larger kernels (export.fusions; opset 23); False writes them as traced.
    ``merged``: also write `experts.onnx`, every expert in one graph (export.merged_experts; two experts or more).
    ``units``: of the state and actions, "rad" or "deg" (kinrt_edge/core/units.py), when the checkpoint does not say;
    None: the checkpoint's, else rad."""
    out_dir = Path(out_dir)
    bundle_writer.check_target(out_dir, force)  # before loading: refusing must not wait for a large checkpoint
    bundle_writer.remove_stale_staging(out_dir)
    loaded_here = not isinstance(checkpoint, Checkpoint)
    ckpt = load_checkpoint(checkpoint) if loaded_here else checkpoint
    cfg, model = ckpt.config, ckpt.model.eval()
    problems = ckpt.problems()  # load_checkpoint refuses these too; a Checkpoint object may come from anywhere
    if problems:
        raise ExportError(
            f"cannot export this checkpoint: {join_problems(problems)}; export an earlier checkpoint of the run, or fix these values"
        )
    if cfg.num_experts > 0 and cfg.top_k != 1:
        raise ExportError(
            f"top_k={cfg.top_k}: per-expert graphs fold shared + ONE expert, which is exact only for top-1 routing. "
            "Export a top-1 checkpoint (top_k=1) or serve this one with torch."
        )
    if steps < 1:
        raise ExportError(f"--steps must be >= 1, got {steps}")
    units = resolve_units(ckpt, units)

    if tokenizer is not None:  # before the parity samples: they are tokenized through the bundle's own tokenizer
        ckpt = replace(
            ckpt, tokenizer=tokenizer_file.load_for_model(tokenizer, cfg, prompt_format, len(ckpt.joint_names), prompt_state_dim)
        )
    elif prompt_format is not None:
        raise ExportError("--prompt-format applies to a SentencePiece tokenizer; pass --tokenizer paligemma_tokenizer.model too")

    samples = parity_samples(ckpt, parity_count, seed)
    rtc = rtc_spec(cfg)
    with bundle_writer.staged_bundle(out_dir) as tmp:
        # what the graphs are exported for, sealed into the prefix graph (hashed in the manifest): see contract_digest
        digest = contract_digest(
            cfg, steps, ckpt.joint_names, ckpt.delta_mask, ckpt.state_stats, ckpt.action_stats, ckpt.tokenizer, rtc, units
        )
        prefix_spec, expert_specs, sharing = _write_graphs(model, samples[0], steps, digest, tmp, progress, fuse)
        if tokenizer is not None:  # hashed into the manifest's files with the graphs by write_manifest
            tokenizer_file.copy_into(ckpt.tokenizer, tokenizer, tmp)
        progress(f"checking parity against torch on {len(samples)} seeded observations")
        report = check_parity(
            ckpt, tmp / prefix_spec.file, [tmp / g.file for g in expert_specs], steps, samples, release_model=release_model or loaded_here
        )
        if not report.worst() <= tolerance or report.router_agreement < 1.0:  # `not <=`: NaN fails
            raise ExportError(
                f"parity failed: max abs error {report.worst():.3g} (tolerance {tolerance:g}), router agreement "
                f"{report.router_agreement:.0%} (must be 100%); details {report.to_dict()}"
            )
        manifest = Manifest(
            config=cfg,
            steps=steps,
            joint_names=tuple(ckpt.joint_names),
            delta_mask=tuple(ckpt.delta_mask),
            state_stats=ckpt.state_stats,
            action_stats=ckpt.action_stats,
            tokenizer=ckpt.tokenizer,
            prefix=prefix_spec,
            experts=expert_specs,
            weight_sharing=sharing,
            parity={**report.to_dict(), "tolerance": tolerance, "seed": seed},
            checkpoint_extra=ckpt.extra,
            # the prompts `train` saw per task, so the runtime prompts each task the same way; None when unknown
            task_prompts=ckpt.extra.get("task_prompts"),
            rtc=rtc,
            units=units,
            start_pose=_start_pose(ckpt),
        )
        if merged:
            progress("merging the expert graphs into one (experts.onnx)")
            manifest = add_merged_experts(tmp, manifest)
        manifest = write_manifest(tmp, manifest)
    return replace(manifest, root=out_dir)
