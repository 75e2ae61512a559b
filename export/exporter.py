"""`kinrt-edge export ckpt.pt -o bundle/`: checkpoint -> prefix graph + one graph per expert, parity-checked.

The bundle is built in a temporary folder beside the target and moved into place only
after parity passed and the manifest is written, so a failed export never leaves a
half-written bundle and never destroys the previous one.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import onnx_ir as ir
import onnxscript.optimizer
import torch

from export import bundle_writer, tokenizer_file
from export.checkpoint import Checkpoint, join_problems, load_checkpoint
from export.graphs import ExpertGraph, FoldedFFN, PrefixGraph
from export.parity import check_parity, parity_samples
from kinrt_edge.core.errors import ExportError
from kinrt_edge.core.graph_io import EXPERT_INPUTS, EXPERT_OUTPUTS, PREFIX_OUTPUTS, prefix_input_names
from kinrt_edge.core.manifest import CONTRACT_KEY, Manifest, contract_digest, write_manifest

FP32_TOLERANCE = 1e-4
# Fold only small constants: big weights must stay separate initializers (shared halves, dedup).
FOLD_LIMIT = 1024


def to_ir(module: torch.nn.Module, args: tuple, input_names: list[str], output_names: list[str]) -> ir.Model:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        logging.getLogger("torch.onnx").setLevel(logging.ERROR)
        program = torch.onnx.export(
            module, args, None, dynamo=True, optimize=False, verbose=False, input_names=input_names, output_names=output_names
        )
    model = onnxscript.optimizer.optimize(program.model, input_size_limit=FOLD_LIMIT, output_size_limit=FOLD_LIMIT)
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
) -> Manifest:
    """``tokenizer``: a SentencePiece `.model` file (PaliGemma's) the bundle carries and the runtime prompts with, in
    openpi's ``prompt_format`` (default: the one the model's state_mode takes); None keeps the checkpoint's tokenizer."""
    out_dir = Path(out_dir)
    bundle_writer.check_target(out_dir, force)  # before loading: refusing must not wait for a large checkpoint
    bundle_writer.remove_stale_staging(out_dir)
    ckpt = checkpoint if isinstance(checkpoint, Checkpoint) else load_checkpoint(checkpoint)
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

    if tokenizer is not None:  # before the parity samples: they are tokenized through the bundle's own tokenizer
        ckpt = replace(
            ckpt, tokenizer=tokenizer_file.load_for_model(tokenizer, cfg, prompt_format, len(ckpt.joint_names), prompt_state_dim)
        )
    elif prompt_format is not None:
        raise ExportError("--prompt-format applies to a SentencePiece tokenizer; pass --tokenizer paligemma_tokenizer.model too")

    samples = parity_samples(ckpt, parity_count, seed)
    prefix_inputs = list(prefix_input_names(cfg.state_mode))
    example = tuple(torch.from_numpy(samples[0].graph_inputs[n]) for n in prefix_inputs)
    prefix_graph = PrefixGraph(model).eval()
    progress("exporting the prefix graph")
    prefix_ir = to_ir(prefix_graph, example, prefix_inputs, list(PREFIX_OUTPUTS))
    with torch.no_grad():
        k, v, mask, _, _ = prefix_graph(*example)
    expert_graph = ExpertGraph(model, 0, steps).eval()
    progress(f"exporting the expert graph ({steps} Euler steps unrolled)")
    noise = torch.from_numpy(samples[0].noise)
    expert_ir = to_ir(expert_graph, (noise, k, v, mask), list(EXPERT_INPUTS), list(EXPERT_OUTPUTS))
    expert_irs = [expert_ir] + [_swap_expert_weights(expert_ir, expert_graph, e) for e in range(1, max(cfg.num_experts, 1))]

    with bundle_writer.staged_bundle(out_dir) as tmp:
        prefix_spec = bundle_writer.graph_spec(prefix_ir, "prefix.onnx")
        expert_specs = tuple(bundle_writer.graph_spec(m, f"expert_{e}.onnx") for e, m in enumerate(expert_irs))
        # what the graphs are exported for, sealed into the prefix graph (hashed in the manifest): see contract_digest
        prefix_ir.metadata_props[CONTRACT_KEY] = contract_digest(
            cfg, steps, ckpt.joint_names, ckpt.delta_mask, ckpt.state_stats, ckpt.action_stats, ckpt.tokenizer
        )
        bundle_writer.write_graph(prefix_ir, tmp, "prefix")
        sharing = bundle_writer.write_expert_graphs(expert_irs, tmp)
        if tokenizer is not None:  # hashed into the manifest's files with the graphs by write_manifest
            tokenizer_file.copy_into(ckpt.tokenizer, tokenizer, tmp)
        progress(f"checking parity against torch on {len(samples)} seeded observations")
        report = check_parity(ckpt, tmp / prefix_spec.file, [tmp / g.file for g in expert_specs], steps, samples)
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
        )
        manifest = write_manifest(tmp, manifest)
    return replace(manifest, root=out_dir)
