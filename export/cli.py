"""The training-side commands of `kinrt-edge`: init-checkpoint, cluster, train, export.

Registered through the `kinrt_edge.commands` entry point (pyproject.toml), so the edge CLI
never imports this package. This module imports only typer and the edge core, so the commands
are listed even where the training extra is missing; each imports its torch/onnx/sklearn work
when it runs, and a missing extra is one line naming the install.
"""

from __future__ import annotations

import contextlib
import functools
import tempfile
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from kinrt_edge.cli_support import (
    ActionModeName,
    ClusterSource,
    PresetName,
    PromptFormatName,
    QuantizationName,
    RouterType,
    RoutingName,
    StateModeName,
    clear_errors,
    console,
    flag_group,
)
from kinrt_edge.core.errors import ExportError
from kinrt_edge.plugins import missing_extra


def lerobot_camera_option():
    return typer.Option(
        None,
        "--lerobot-camera",
        help="LeRobot datasets: DATASET_KEY=CAMERA (e.g. observation.images.top=base_0_rgb), repeatable; default: keys named "
        "after the policy's cameras or the DIYRobot's cam_high/cam_left_wrist/cam_right_wrist.",
    )


def lerobot_keys(cameras: Optional[list[str]], state: str, action: str, units: str):
    """The LeRobot key mapping from the command's options (ignored for this project's own datasets)."""
    from kinrt_edge.data.lerobot_format import LeRobotKeys, parse_camera_map

    return LeRobotKeys(cameras=parse_camera_map(cameras), state=state, action=action, units=units)


STATE_HELP = "LeRobot datasets: the 14-D state key."
ACTION_HELP = "LeRobot datasets: the 14-D action key."
UNITS_HELP = (
    "LeRobot datasets: units of state and action: auto (what the dataset records, else degrees as the DIYRobot records), deg or rad."
)


def needs_training_extra(fn):
    """Turn a missing torch/onnx/scikit-learn into one line naming `pip install 'kinrt-edge[export]'`."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except ModuleNotFoundError as err:
            if err.name and err.name.split(".")[0] in ("torch", "onnx", "onnxscript", "onnx_ir", "sklearn"):
                raise missing_extra(f"`kinrt-edge {fn.__name__.removesuffix('_cmd').replace('_', '-')}`", err) from None
            raise

    return wrapper


def init_checkpoint(
    preset: PresetName = typer.Option("tiny", help="Model size: tiny (tests), demo (embedded demo), paper (the paper's widths)."),
    output: Path = typer.Option(..., "-o", "--output", help="Where to write ckpt.pt."),
    seed: int = typer.Option(0, help="Seed of the random weights."),
    layers: Optional[int] = typer.Option(None, min=1, help="Reduce the ViT and MoT depth (paper widths on a small machine)."),
    state_mode: Optional[StateModeName] = typer.Option(
        None, help="tokens (pi0.5: discretized in the prompt) or linear (one projected token)."
    ),
    router_type: Optional[RouterType] = typer.Option(None, help="linear (paper) or mlp (public KinRT code)."),
    top_k: Optional[int] = typer.Option(None, min=1, help="Experts per observation (export needs 1)."),
):
    """Write a random, valid KinRT checkpoint (for tests and benchmarks)."""
    from export.checkpoint import random_checkpoint, save_checkpoint

    overrides = {k: v for k, v in dict(state_mode=state_mode, router_type=router_type, top_k=top_k).items() if v is not None}
    ckpt = random_checkpoint(preset, seed, layers=layers, **overrides)
    save_checkpoint(ckpt, output)
    params = sum(p.numel() for p in ckpt.model.parameters())
    console.print(f"wrote {output}: preset {preset}, {params / 1e6:.1f} M parameters, seed {seed}")


def cluster(
    data: Path = typer.Argument(..., help="Dataset folder written by `kinrt-edge collect`, or a LeRobot v2.1/v3.0 dataset folder."),
    k: int = typer.Option(4, "--k", min=1, help="Number of kinematic archetypes (= MoE experts)."),
    output: Path = typer.Option(Path("labels.npz"), "-o", "--output", help="Labels file to write."),
    source: ClusterSource = typer.Option(
        "action+velocity", help="What to cluster: action+velocity (the paper's), action, velocity, or task."
    ),
    seed: int = typer.Option(0, help="Seed of the K-means initialisation and the fit subsample."),
    pca_dim: int = typer.Option(64, min=1, help="PCA dimensions before K-means."),
    max_fit_frames: int = typer.Option(50_000, min=1, help="Fit on at most this many frames; label all."),
    lerobot_camera: Optional[list[str]] = lerobot_camera_option(),
    lerobot_state: str = typer.Option("observation.state", help=STATE_HELP),
    lerobot_action: str = typer.Option("action", help=ACTION_HELP),
    units: str = typer.Option("auto", help=UNITS_HELP),
    force: bool = typer.Option(False, help="Replace an existing labels file at -o. Any other file or folder is refused."),
) -> None:
    """Kinematic archetype clustering of every frame's 50-step action chunk into router labels."""
    from export import clustering
    from kinrt_edge.core.outputs import check_output
    from kinrt_edge.data.archetypes import save_labels
    from kinrt_edge.data.dataset_sources import open_dataset

    dataset = open_dataset(data, keys=lerobot_keys(lerobot_camera, lerobot_state, lerobot_action, units))
    check_output(output, "a labels file", clustering.is_labels_file, force, command="kinrt-edge cluster")  # before the fit
    with console.status(f"clustering {len(dataset)} frames of {len(dataset.episodes)} episodes"):
        try:
            result, chunks = clustering.cluster_dataset(
                dataset, k, source=source, seed=seed, pca_dim=pca_dim, max_fit_frames=max_fit_frames
            )
        except ValueError as err:
            raise typer.BadParameter(str(err)) from None
    save_labels(output, result)
    out = Console()
    motions = clustering.describe_clusters(result, chunks, dataset.meta.control_hz)
    for table in clustering.report_tables(result, motions):
        out.print(table)
    if result.model is not None:
        kept = result.model.pca_explained_variance_ratio.sum()
        out.print(f"PCA {len(result.model.pca_components)} dims keep {100 * kept:.1f} % of the variance")
    out.print(f"wrote {output}")


# The flags that make a TrainConfig (export/train.py, imported only when `train` runs): field -> (type, option).
TRAIN_FLAGS: dict[str, tuple[object, object]] = {
    "preset": (PresetName, lambda: typer.Option("demo", help="Model preset.")),
    "routing": (
        RoutingName,
        lambda: typer.Option("kinrt", help="kinrt (supervised router), implicit (action loss only) or dense (no experts)."),
    ),
    "steps": (int, lambda: typer.Option(9000, min=1, help="Optimizer steps (9,000: about an hour on one core here).")),
    "batch_size": (int, lambda: typer.Option(32, min=1, help="Frames per optimizer step.")),
    "lr": (float, lambda: typer.Option(1.5e-3, min=0.0, help="Peak learning rate (linear warmup, cosine decay to 10 %).")),
    "alpha": (float, lambda: typer.Option(0.5, min=0.0, max=1.0, help="Balanced sampling coefficient (kinrt routing only).")),
    "router_loss_coef": (float, lambda: typer.Option(0.05, min=0.0, help="Weight of the supervised router cross-entropy.")),
    "router_noise_std": (
        float,
        lambda: typer.Option(1.0, "--router-noise", min=0.0, help="Std of the exploration noise on router logits (training only)."),
    ),
    "router_temperature": (float, lambda: typer.Option(1.0, "--temperature", min=1e-6, help="Router softmax temperature.")),
    "ema_decay": (
        float,
        lambda: typer.Option(0.999, min=0.0, max=0.99999, help="The checkpoint holds this EMA of the weights (0: the raw weights)."),
    ),
    "seed": (int, lambda: typer.Option(0, help="Seed of the initialisation, the sampler and the flow-matching noise.")),
    "rtc_max_delay": (
        int,
        lambda: typer.Option(
            0, min=0, help="Training-time real-time chunking: give each chunk's first d <= D actions clean (flow time 0), not in the loss."
        ),
    ),
    "rtc_delays": (
        str,
        lambda: typer.Option(
            "uniform",
            help="How --rtc-max-delay's d is drawn: uniform over 0..D; exponential, P(d) ~ e^-d; mixed, 0 half the time, else 1..D.",
        ),
    ),
    "rtc_prefix_noise": (
        float,
        lambda: typer.Option(
            0.0, help="With --rtc-max-delay: std of a per-sample offset and drift added to the committed actions (normalized units)."
        ),
    ),
    "rtc_noise_recovery": (
        int,
        lambda: typer.Option(
            0,
            help="With --rtc-prefix-noise: over how many actions after the commitments the target fades from their offset back to the demonstration.",
        ),
    ),
    "norm_stats": (
        str,
        lambda: typer.Option(
            "computed",
            help="computed from the frames, or dataset: a LeRobot dataset's own meta/stats.json (state; absolute action joints).",
        ),
    ),
}


@flag_group("config", TRAIN_FLAGS, dict)
def train_cmd(
    data: Path = typer.Argument(..., help="Dataset folder written by `kinrt-edge collect`, or a LeRobot v2.1/v3.0 dataset folder."),
    labels: Optional[Path] = typer.Option(None, help="labels.npz from `kinrt-edge cluster` (needed by --routing kinrt)."),
    output: Path = typer.Option(Path("ckpt.pt"), "-o", "--output", help="Checkpoint to write (plus <output>.state to resume)."),
    config: dict = None,  # TRAIN_FLAGS: the TrainConfig's fields, one flag each
    threads: Optional[int] = typer.Option(None, min=1, help="torch threads (default: all cores)."),
    resume: bool = typer.Option(False, help="Continue from <output>.state if it exists."),
    force: bool = typer.Option(False, help="Replace an existing KinRT checkpoint at -o (and its .state). Any other file there is refused."),
    init_from: Optional[Path] = typer.Option(
        None, help="Fine-tune: start from this checkpoint's weights (same preset and routing), a fresh optimizer and schedule."
    ),
    lerobot_camera: Optional[list[str]] = lerobot_camera_option(),
    lerobot_state: str = typer.Option("observation.state", help=STATE_HELP),
    lerobot_action: str = typer.Option("action", help=ACTION_HELP),
    units: str = typer.Option("auto", help=UNITS_HELP),
):
    """Train a KinRT policy (flow matching + supervised router + balanced sampling) on CPU."""
    from export.train import TrainConfig, check_train_output, train

    check_train_output(output, force, resume)  # before the data is loaded
    tc = TrainConfig(**config)
    keys = lerobot_keys(lerobot_camera, lerobot_state, lerobot_action, units)
    with _train_progress(tc.steps) as show:
        ckpt = train(data, labels, output, tc, resume=resume, progress=show, threads=threads, keys=keys, init_from=init_from)
    console.print(f"wrote {output} ({ckpt.extra['step']} steps, {tc.routing} routing)")


@contextlib.contextmanager
def _train_progress(steps: int):
    """A progress bar fed by train()'s per-step reports; a log that is not a terminal gets a line every 50 steps."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    with Progress(
        TextColumn("[bold]train"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TextColumn("{task.fields[info]}"),
        TimeRemainingColumn(),
        console=console,
    ) as bar:
        job = bar.add_task("train", total=steps, info="loading data")

        def show(r):
            acc = "" if r["router_acc"] is None else f" router acc {r['router_acc']:.2f}"
            info = f"loss {r['loss']:.3f} (action {r['action_loss']:.3f}, router {r['router_loss']:.3f}){acc}"
            bar.update(job, completed=r["step"], info=info)
            if not console.is_terminal and r["step"] % 50 == 0:  # logs to a file get a line now and then
                console.print(f"step {r['step']}/{steps} {info} ({r['seconds']:.0f} s)")

        yield show


def export_cmd(
    checkpoint: Path = typer.Argument(
        ..., help="ckpt.pt from `init-checkpoint` or `train`, or an openpi / KinRT JAX checkpoint's <step> directory (Orbax params)."
    ),
    output: Path = typer.Option(..., "-o", "--output", help="Bundle folder to write."),
    steps: int = typer.Option(10, min=1, help="Fixed number of Euler denoising steps unrolled into each expert graph."),
    force: bool = typer.Option(
        False, help="Replace an existing bundle (only once the new one is complete). Any other non-empty folder or file is refused."
    ),
    parity_samples: int = typer.Option(4, min=1, help="Seeded observations for the torch-vs-ONNX Runtime parity check."),
    fuse: bool = typer.Option(
        True, help="Rewrite the graphs into fewer, larger kernels (RMSNorm, rotary, attention; ONNX opset 23). --no-fuse: as traced."
    ),
    merged_experts: bool = typer.Option(
        True, help="Also write experts.onnx: every expert in one graph, so one session holds their shared weights once."
    ),
    quantize: Optional[QuantizationName] = typer.Option(
        None,
        help="Write a quantized variant, checked against fp32 (action error <= 2 % of range, router agreement >= 99 %): "
        "int8 (dynamic), int8-weights or int4 (weight-only, block-wise MatMulNBits), int8-tokens (per-token activations in "
        "the prefix: the fast one that passes the gate). export/quantize.py says more; `kinrt-edge bench --quantize` times them.",
    ),
    fidelity_data: Optional[Path] = typer.Option(
        None,
        exists=True,
        file_okay=False,
        help="With --quantize: a held-out demonstration set (ours or LeRobot); the fidelity gate then runs on 16 of its frames, "
        "what the robot's cameras show, instead of on synthetic observations (recorded beside).",
    ),
    tokenizer: Optional[Path] = typer.Option(
        None,
        help="PaliGemma SentencePiece model (paligemma_tokenizer.model) to carry in the bundle and prompt with as openpi does. "
        "Default: one named paligemma_tokenizer.model or tokenizer.model next to the checkpoint, else the checkpoint's own tokenizer.",
    ),
    prompt_format: Optional[PromptFormatName] = typer.Option(
        None, help="openpi's prompt layout with --tokenizer: pi05 (state in the prompt) or pi0; default: the one the model takes."
    ),
    checkpoint_tokenizer: bool = typer.Option(
        False, "--checkpoint-tokenizer", help="Keep the checkpoint's own tokenizer even when a tokenizer model sits next to it."
    ),
    asset_id: Optional[str] = typer.Option(None, help="openpi: the assets/<asset_id>/norm_stats.json to use (default: the only one)."),
    vit_heads: Optional[int] = typer.Option(
        None, min=1, help="openpi PyTorch / LeRobot: SigLIP's head count when it is not openpi's So400m/14 (16 heads)."
    ),
    action_mode: ActionModeName = typer.Option(
        "delta",
        help="openpi: delta if the model was trained on arm joints relative to the state (KinRT's DIYRobot configs), else absolute.",
    ),
    units: Optional[str] = typer.Option(
        None,
        help="Units of the checkpoint's state and actions when its metadata does not say: rad (default; arm joints in radians, "
        "grippers in metres) or deg (the DIYRobot's recordings: degrees, grippers as motor angle). The robot converts at its boundary.",
    ),
):
    """Fold the router and each top-1 expert into ONNX graphs, check parity against torch, write a bundle."""
    import os

    from export import bundle_writer
    from export.exporter import export_bundle
    from export.quantize import quantize_bundle

    output = Path(os.path.abspath(output))  # `-o .` too has a parent to stage in
    tokenizer = _export_tokenizer(checkpoint, tokenizer, checkpoint_tokenizer)
    if fidelity_data is not None and not quantize:
        raise typer.BadParameter("--fidelity-data checks a quantized variant; pass --quantize METHOD with it")
    bundle_writer.check_target(output, force)  # only a bundle or an empty folder is replaced; refused before any work
    bundle_writer.remove_stale_staging(output, ("fp32", *bundle_writer.STAGING_KINDS))
    checkpoint = _read_checkpoint(checkpoint, tokenizer, asset_id=asset_id, action_mode=action_mode, vit_heads=vit_heads)
    output.parent.mkdir(parents=True, exist_ok=True)
    with console.status("exporting") as status, tempfile.TemporaryDirectory(dir=output.parent, prefix=f".{output.name}.fp32-") as tmp:
        fp32_dir = Path(tmp) / "fp32" if quantize else output
        manifest = export_bundle(
            checkpoint,
            fp32_dir,
            steps=steps,
            force=force,
            parity_count=parity_samples,
            fuse=fuse,
            merged=merged_experts,
            progress=lambda msg: status.update(msg),
            tokenizer=tokenizer,
            prompt_format=prompt_format,
            prompt_state_dim=None if isinstance(checkpoint, Path) else checkpoint.extra["source"].get("prompt_state_dim"),
            release_model=True,  # nothing here runs the torch model after parity: free it before ORT loads the graphs
            units=units,
        )
        if quantize:
            manifest = quantize_bundle(
                fp32_dir, output, method=quantize, force=force, progress=lambda msg: status.update(msg), fidelity_data=fidelity_data
            )
    _print_export(manifest, output, steps, quantize)


def _export_tokenizer(checkpoint: Path, tokenizer: Optional[Path], checkpoint_tokenizer: bool) -> Optional[Path]:
    """--tokenizer, else a tokenizer model next to the checkpoint (said so), unless --checkpoint-tokenizer keeps its own."""
    from export import tokenizer_file

    if tokenizer is not None and checkpoint_tokenizer:
        raise typer.BadParameter("--tokenizer and --checkpoint-tokenizer exclude each other; pass one")
    if tokenizer is None and not checkpoint_tokenizer and (tokenizer := tokenizer_file.beside_checkpoint(checkpoint)) is not None:
        console.print(
            f"using the tokenizer {tokenizer} found next to the checkpoint "
            "(--tokenizer FILE to choose another, --checkpoint-tokenizer to keep the checkpoint's own)"
        )
    return tokenizer


def _read_checkpoint(checkpoint: Path, tokenizer: Optional[Path], **options):
    """A KinRT checkpoint stays a path (the exporter reads it); an openpi / LeRobot / JAX one is read here (``options``:
    asset_id, action_mode, vit_heads) and needs the SentencePiece tokenizer it prompts with."""
    from export import checkpoint_sources as sources

    source = sources.detect(checkpoint)
    console.print(f"{checkpoint}: {source.kind.value}")
    if source.kind is sources.SourceKind.KINRT_EDGE:
        return checkpoint
    if tokenizer is None:
        raise ExportError(
            f"a {source.kind.value} prompts with PaliGemma's SentencePiece tokenizer: pass --tokenizer paligemma_tokenizer.model "
            "(openpi's file, gs://big_vision/paligemma_tokenizer.model), or put it next to the checkpoint"
        )
    with console.status("reading the checkpoint"):
        loaded = sources.load_source(source, **options)
    console.print(sources.describe(loaded.config))
    return loaded


def _print_export(manifest, output: Path, steps: int, quantize: Optional[str]) -> None:
    parity = manifest.parity
    console.print(
        f"wrote {output}: prefix + {manifest.num_experts} expert graphs, T={steps}; parity max abs err "
        f"{max(parity['end_to_end_max_abs_err'], *parity['expert_max_abs_err']):.2e}, router agreement {parity['router_agreement']:.0%}"
        + (" (fp32, before quantization)" if quantize else "")
    )
    if quantize:
        f = manifest.fidelity
        console.print(
            f"{quantize} vs fp32 on {f['samples']} {f.get('observations', 'synthetic observations')}: max abs action error {f['max_abs_err']:.2e} "
            f"({f['max_abs_err_pct_range']:.2f} % of the action range), router agreement {f['router_agreement']:.0%}"
        )


def merge_experts_cmd(bundle: Path = typer.Argument(..., help="A bundle folder with two expert graphs or more.")):
    """Add experts.onnx to a bundle exported without it: every expert in one graph, the shared weights held once."""
    from export.merged_experts import merge_into_bundle

    with console.status("merging the expert graphs"):
        manifest = merge_into_bundle(bundle)
    console.print(
        f"wrote {bundle / manifest.merged_experts.file}: {manifest.num_experts} experts in one graph, "
        f"max abs difference to the expert graphs {manifest.parity['merged_experts_max_abs_diff']:.1e}"
    )


def fuse_bundle_cmd(bundle: Path = typer.Argument(..., help="An fp32 bundle exported with --no-fuse or before the fusions.")):
    """Rewrite a bundle's graphs into this exporter's fused kernels (no checkpoint needed), checked against them."""
    from export.fuse_bundle import fuse_bundle

    with console.status("fusing the bundle's graphs"):
        manifest = fuse_bundle(bundle)
    record = manifest.parity["fused_against_previous_graphs"]
    worst = max(record["prefix_max_abs_diff"], *record["expert_max_abs_diff"])
    console.print(f"fused {bundle}: {record['fusions']}; max abs difference to the graphs it replaced {worst:.1e}")


def add_inpainting_cmd(bundle: Path = typer.Argument(..., help="An fp32 bundle exported before real-time chunking.")):
    """Give a bundle exported before real-time chunking in-graph inpainting of committed actions (no checkpoint needed)."""
    from export.inpaint_bundle import add_inpainting

    with console.status("adding inpainting to the expert graphs"):
        manifest = add_inpainting(bundle)
    record = manifest.parity["inpainting_added"]
    console.print(
        f"{bundle}: the expert graphs take up to {manifest.rtc['max_delay']} committed actions (inpainting); at d = 0 "
        f"max abs difference to the graphs they replaced {max(record['d0_max_abs_diff']):.1e}"
    )


def register(app: typer.Typer) -> None:
    """The `kinrt_edge.commands` entry point: add the training-side commands to the `kinrt-edge` app."""
    commands = (
        ("init-checkpoint", init_checkpoint),
        ("cluster", cluster),
        ("train", train_cmd),
        ("export", export_cmd),
        ("merge-experts", merge_experts_cmd),
        ("fuse-bundle", fuse_bundle_cmd),
        ("add-inpainting", add_inpainting_cmd),
    )
    for name, fn in commands:
        app.command(name)(clear_errors(needs_training_extra(fn)))
