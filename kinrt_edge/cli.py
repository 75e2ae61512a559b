"""The `kinrt-edge` command line (typer).

Each command is a thin wrapper: parse options, call the module that owns the
work, print with rich, turn a KinRTError into one clear message and exit 1.
Training-side commands import `export` (torch) lazily inside the command so
the edge install never needs it.
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from firmware_bridge.errors import BridgeError
from kinrt_edge.errors import KinRTError

app = typer.Typer(add_completion=False, no_args_is_help=True, help="kinrt-edge: export, verify, run and benchmark KinRT policies on the DIYRobot.")
console = Console(stderr=True, soft_wrap=True)  # one error = one line, never wrapped


def clear_errors(fn):
    """Print a KinRTError (or the CAN bridge's BridgeError) as one line and exit 1 instead of a traceback."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except (KinRTError, BridgeError) as err:
            console.print(f"[bold red]error:[/] {err}")
            raise typer.Exit(1) from None

    return wrapper


@app.callback()
def _commands() -> None:
    # A callback keeps `kinrt-edge <command>` a group even while only one command exists.
    pass


@app.command()
@clear_errors
def cluster(
    data: Path = typer.Argument(..., help="Dataset folder written by `kinrt-edge collect`."),
    k: int = typer.Option(4, "--k", min=1, help="Number of kinematic archetypes (= MoE experts)."),
    output: Path = typer.Option(Path("labels.npz"), "-o", "--output", help="Labels file to write."),
    source: str = typer.Option(
        "action+velocity", help="What to cluster: action+velocity (the paper's), action, velocity, or task."
    ),
    seed: int = typer.Option(0, help="Seed of the K-means initialisation and the fit subsample."),
    pca_dim: int = typer.Option(64, min=1, help="PCA dimensions before K-means."),
    max_fit_frames: int = typer.Option(50_000, min=1, help="Fit on at most this many frames; label all."),
) -> None:
    """Kinematic archetype clustering of every frame's 50-step action chunk into router labels."""
    try:
        import sklearn  # noqa: F401  (training extra)
        from export import clustering
    except ImportError as err:
        raise KinRTError(f"`cluster` needs the training extras ({err.name} is missing): "
                         "pip install 'kinrt-edge[export]'") from None
    from kinrt_edge.dataset import DemoDataset

    dataset = DemoDataset(data)
    with console.status(f"clustering {len(dataset)} frames of {len(dataset.episodes)} episodes"):
        try:
            result, chunks = clustering.cluster_dataset(
                dataset, k, source=source, seed=seed, pca_dim=pca_dim, max_fit_frames=max_fit_frames
            )
        except ValueError as err:
            raise typer.BadParameter(str(err)) from None
    clustering.save_labels(output, result)
    out = Console()
    motions = clustering.describe_clusters(result, chunks, dataset.meta.control_hz)
    for table in clustering.report_tables(result, motions):
        out.print(table)
    if result.model is not None:
        kept = result.model.pca_explained_variance_ratio.sum()
        out.print(f"PCA {len(result.model.pca_components)} dims keep {100 * kept:.1f} % of the variance")
    out.print(f"wrote {output}")


@app.command()
@clear_errors
def collect(
    task: str = typer.Option("all", help="'all' or comma-separated task names."),
    episodes: int = typer.Option(100, min=1, help="Successful demonstrations wanted per task."),
    output: Path = typer.Option(Path("data"), "-o", "--output", help="Dataset folder (resumes a compatible one)."),
    image_size: int = typer.Option(64, min=8, help="Camera images are rendered at this size (the model's)."),
    seed: int = typer.Option(0, help="First episode seed; episodes use seed, seed+1, ..."),
    control_hz: float = typer.Option(20.0, min=1.0, help="Control rate the frames are recorded at."),
    keep_failed: bool = typer.Option(False, help="Also store failed episodes (flagged; the loader hides them)."),
) -> None:
    """Record scripted-expert demonstrations in the MuJoCo sim: cameras, joint state, commanded targets."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from kinrt_edge import collect as collection

    tasks = collection.resolve_tasks(task)
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                  console=console) as progress:
        bars = {name: progress.add_task(name, total=episodes) for name in tasks}

        def show(name, episode, tally):
            progress.update(bars[name], completed=min(tally.kept, episodes),
                            description=f"{name} (expert {tally.successes}/{tally.attempts} ok)")

        tallies = collection.collect(output, tasks, episodes, image_size=image_size, seed=seed,
                                     control_hz=control_hz, keep_failed=keep_failed, on_episode=show)
    for name, tally in tallies.items():
        if tally.kept < episodes:
            console.print(f"[yellow]warning:[/] {name}: only {tally.kept} of {episodes} episodes succeeded "
                          f"after {tally.attempts} attempts")
    Console().print(f"wrote {output}: " + ", ".join(f"{n} {t.kept}" for n, t in tallies.items()))


@app.command("init-checkpoint")
@clear_errors
def init_checkpoint(
    preset: str = typer.Option("tiny", help="Model size: tiny (tests), demo (embedded demo), paper (the paper's widths)."),
    output: Path = typer.Option(..., "-o", "--output", help="Where to write ckpt.pt."),
    seed: int = typer.Option(0, help="Seed of the random weights."),
    layers: Optional[int] = typer.Option(None, help="Reduce the ViT and MoT depth (paper widths on a small machine)."),
    state_mode: Optional[str] = typer.Option(None, help="tokens (pi0.5: discretized in the prompt) or linear (one projected token)."),
    router_type: Optional[str] = typer.Option(None, help="linear (paper) or mlp (public KinRT code)."),
    top_k: Optional[int] = typer.Option(None, help="Experts per observation (export needs 1)."),
):
    """Write a random, valid KinRT checkpoint (for tests and benchmarks)."""
    from export.checkpoint import random_checkpoint, save_checkpoint

    overrides = {k: v for k, v in dict(state_mode=state_mode, router_type=router_type, top_k=top_k).items() if v is not None}
    ckpt = random_checkpoint(preset, seed, layers=layers, **overrides)
    save_checkpoint(ckpt, output)
    params = sum(p.numel() for p in ckpt.model.parameters())
    console.print(f"wrote {output}: preset {preset}, {params / 1e6:.1f} M parameters, seed {seed}")


@app.command("export")
@clear_errors
def export_cmd(
    checkpoint: Path = typer.Argument(..., help="ckpt.pt from `init-checkpoint` or `train`."),
    output: Path = typer.Option(..., "-o", "--output", help="Bundle folder to write."),
    steps: int = typer.Option(10, help="Fixed number of Euler denoising steps unrolled into each expert graph."),
    force: bool = typer.Option(False, help="Replace an existing bundle (only once the new one is complete)."),
    parity_samples: int = typer.Option(4, help="Seeded observations for the torch-vs-ONNX Runtime parity check."),
    quantize: Optional[str] = typer.Option(None, help="int8: write the int8 variant (ONNX Runtime dynamic quantization), checked against fp32."),
):
    """Fold the router and each top-1 expert into ONNX graphs, check parity against torch, write a bundle."""
    import tempfile

    from export.exporter import export_bundle

    if quantize not in (None, "int8"):
        raise typer.BadParameter(f"--quantize {quantize!r}: the only quantization is int8")
    if quantize and output.exists() and not force:
        raise KinRTError(f"{output} already exists; pass --force to replace it (the old bundle is kept until the new one is complete)")
    output.parent.mkdir(parents=True, exist_ok=True)
    with console.status("exporting") as status, tempfile.TemporaryDirectory(dir=output.parent, prefix=f".{output.name}.fp32-") as tmp:
        fp32_dir = Path(tmp) / "fp32" if quantize else output
        manifest = export_bundle(checkpoint, fp32_dir, steps=steps, force=force, parity_count=parity_samples,
                                 progress=lambda msg: status.update(msg))
        if quantize:
            from export.quantize import quantize_bundle

            manifest = quantize_bundle(fp32_dir, output, force=force, progress=lambda msg: status.update(msg))
    parity = manifest["parity"]
    console.print(
        f"wrote {output}: prefix + {len(manifest['graphs']['experts'])} expert graphs, T={steps}; parity max abs err "
        f"{max(parity['end_to_end_max_abs_err'], *parity['expert_max_abs_err']):.2e}, router agreement {parity['router_agreement']:.0%}"
        + (" (fp32, before quantization)" if quantize else "")
    )
    if quantize:
        f = manifest["fidelity"]
        console.print(f"int8 vs fp32 on {f['samples']} observations: max abs action error {f['max_abs_err']:.2e} "
                      f"({f['max_abs_err_pct_range']:.2f} % of the action range), router agreement {f['router_agreement']:.0%}")


@app.command("check")
@clear_errors
def check(
    bundle: Path = typer.Argument(..., help="Bundle folder."),
    threads: Optional[int] = typer.Option(None, help="ONNX Runtime intra-op threads (default: all cores)."),
    provider: list[str] = typer.Option([], help="ONNX Runtime execution provider(s), e.g. CUDAExecutionProvider."),
):
    """Verify a bundle (version, sha256 of every file, graph IO) and run one chunk on a synthetic observation."""
    import numpy as np
    from rich.table import Table

    from kinrt_edge.runtime import Policy

    policy = Policy.load(bundle, threads=threads, providers=provider or None)
    m = policy.manifest
    rng = np.random.default_rng(0)
    images = {name: rng.integers(0, 256, (480, 640, 3), dtype=np.uint8) for name in m.camera_names}
    state = policy.state_stats.mean.astype(np.float32)
    out = policy.infer(images, "pick box", state, seed=0)
    table = Table(title=f"{bundle}: verified, {m.num_experts} experts, H={m.horizon}, D={m.action_dim}, T={m.steps}")
    table.add_column("stage")
    table.add_column("ms", justify="right")
    for stage, ms in out.timings_ms.items():
        table.add_row(stage, f"{ms:.2f}")
    Console().print(table)
    probs = " ".join(f"{p:.3f}" for p in out.router_probs)
    Console().print(f"expert {out.expert} (router probs {probs}); actions {out.actions.shape}, finite: {bool(np.isfinite(out.actions).all())}")


@app.command("train")
@clear_errors
def train_cmd(
    data: Path = typer.Argument(..., help="Dataset folder written by `kinrt-edge collect`."),
    labels: Optional[Path] = typer.Option(None, help="labels.npz from `kinrt-edge cluster` (needed by --routing kinrt)."),
    preset: str = typer.Option("demo", help="Model preset."),
    output: Path = typer.Option(Path("ckpt.pt"), "-o", "--output", help="Checkpoint to write (plus <output>.state to resume)."),
    routing: str = typer.Option("kinrt", help="kinrt (supervised router), implicit (action loss only) or dense (no experts)."),
    steps: int = typer.Option(9000, min=1, help="Optimizer steps (9,000: about an hour on one core here)."),
    batch_size: int = typer.Option(32, min=1),
    lr: float = typer.Option(1.5e-3, help="Peak learning rate (linear warmup, cosine decay to 10 %)."),
    alpha: float = typer.Option(0.5, help="Balanced sampling coefficient (kinrt routing only)."),
    router_loss_coef: float = typer.Option(0.05, help="Weight of the supervised router cross-entropy."),
    router_noise: float = typer.Option(1.0, help="Std of the exploration noise on router logits (training only)."),
    temperature: float = typer.Option(1.0, help="Router softmax temperature."),
    ema_decay: float = typer.Option(0.999, min=0.0, max=0.99999, help="The checkpoint holds this EMA of the weights (0: the raw weights)."),
    seed: int = typer.Option(0),
    threads: Optional[int] = typer.Option(None, help="torch threads (default: all cores)."),
    resume: bool = typer.Option(False, help="Continue from <output>.state if it exists."),
):
    """Train a KinRT policy (flow matching + supervised router + balanced sampling) on CPU."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from export.train import TrainConfig, train
    tc = TrainConfig(preset=preset, routing=routing, steps=steps, batch_size=batch_size, lr=lr, alpha=alpha,
                     router_loss_coef=router_loss_coef, router_noise_std=router_noise, router_temperature=temperature,
                     ema_decay=ema_decay, seed=seed)
    with Progress(TextColumn("[bold]train"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TextColumn("{task.fields[info]}"), TimeRemainingColumn(), console=console) as bar:
        job = bar.add_task("train", total=steps, info="loading data")

        def show(r):
            acc = "" if r["router_acc"] != r["router_acc"] else f" router acc {r['router_acc']:.2f}"
            info = f"loss {r['loss']:.3f} (action {r['action_loss']:.3f}, router {r['router_loss']:.3f}){acc}"
            bar.update(job, completed=r["step"], info=info)
            if not console.is_terminal and r["step"] % 50 == 0:  # logs to a file get a line now and then
                console.print(f"step {r['step']}/{steps} {info} ({r['seconds']:.0f} s)")

        ckpt = train(data, labels, output, tc, resume=resume, progress=show, threads=threads)
    console.print(f"wrote {output} ({ckpt.extra['step']} steps, {routing} routing)")


@app.command("eval")
@clear_errors
def eval_cmd(
    bundles: list[Path] = typer.Argument(..., help="One or more bundles, evaluated on the same seeds."),
    sim: bool = typer.Option(True, "--sim", help="Evaluate in the MuJoCo sim (the only evaluator)."),
    task: str = typer.Option("all", help="Task name(s) or all."),
    episodes: int = typer.Option(10, min=1, help="Episodes per task."),
    seed: int = typer.Option(10_000, help="First seed (keep it away from the training seeds)."),
    max_steps: Optional[int] = typer.Option(None, min=1),
    actions_per_chunk: int = typer.Option(25, min=1),
    data: Optional[Path] = typer.Option(None, help="Held-out demonstrations for router accuracy."),
    labels: Optional[Path] = typer.Option(None, help="labels.npz whose clustering labels --data."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the report as JSON."),
    torch_checkpoint: Optional[Path] = typer.Option(None, "--torch", help="Run this checkpoint's torch policy instead (needs torch), with the bundle's manifest."),
    out: Path = typer.Option(Path("runs/eval"), help="Folder for the episode summaries."),
    threads: Optional[int] = typer.Option(None),
):
    """Success per task and on average (the paper's table), experts per task, router accuracy; JSON output."""
    from kinrt_edge.evaluate import evaluate, save_report
    from kinrt_edge.sim.run import SimRunOptions, resolve_tasks

    options = SimRunOptions(tasks=resolve_tasks(task), episodes=episodes, seed=seed, max_steps=max_steps,
                            actions_per_chunk=actions_per_chunk, realtime=False, threads=threads, out_dir=out)
    report = evaluate(bundles, options, console, data_dir=data, labels_path=labels, torch_checkpoint=torch_checkpoint)
    if json_out:
        save_report(json_out, report)
        console.print(f"wrote {json_out}")


@app.command("run")
@clear_errors
def run(
    sim: bool = typer.Option(False, "--sim", help="Run on the simulated DIYRobot (MuJoCo, headless)."),
    bundle: Optional[Path] = typer.Option(None, help="Policy bundle (default: the embedded one)."),
    task: str = typer.Option("all", help="handover_pen, pick_box, rotate_screwdriver, pull_bottle, press_button, or all."),
    episodes: int = typer.Option(1, min=1, help="Episodes per task; seeds seed, seed+1, ..."),
    seed: int = typer.Option(0, help="First episode seed (scene randomization and policy noise)."),
    max_steps: Optional[int] = typer.Option(None, min=1, help="Control steps per episode (default: the task's budget)."),
    record: Optional[Path] = typer.Option(None, help="Write a video (.mp4) of the camera views side by side."),
    control_hz: Optional[float] = typer.Option(None, help="Control rate; must match the bundle's (default: the bundle's)."),
    out: Path = typer.Option(Path("runs"), help="Folder for the episode summary JSON files."),
    actions_per_chunk: int = typer.Option(25, min=1, help="Actions executed from each chunk before switching."),
    threads: Optional[int] = typer.Option(None, help="ONNX Runtime intra-op threads (default: all cores)."),
    realtime: bool = typer.Option(True, "--realtime/--fast", help="Sim: pace ticks like the robot, or run flat out."),
    robot: Optional[str] = typer.Option(None, "--robot", help="Run on the DIYRobot over CAN: a channel (can0), or 'virtual' for in-process virtual motors."),
    motors: Optional[Path] = typer.Option(None, help="Robot: motor table TOML (default: the shipped firmware_bridge/motors.toml)."),
    can_interface: str = typer.Option("socketcan", help="Robot: python-can interface carrying the --robot channel (socketcan, slcan, pcan, ...)."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Robot: compute and log every command without enabling the motors."),
    prompt: Optional[str] = typer.Option(None, help="Robot: the instruction (default: the prompt of --task when it names one task)."),
    camera: Optional[list[str]] = typer.Option(None, help="Robot: NAME=SOURCE per camera: device index, video file, image folder or 'synthetic'."),
):
    """Run a policy in closed loop: cameras -> runtime -> safety -> actuators, chunk after chunk."""
    if robot is not None:
        from kinrt_edge.robot.run import RobotRunOptions, parse_cameras, resolve_prompt, run_robot

        if sim:
            raise KinRTError("choose one: --sim or --robot")
        options = RobotRunOptions(robot=robot, prompt=resolve_prompt(prompt, task), episodes=episodes, seed=seed,
                                  max_steps=max_steps, control_hz=control_hz, actions_per_chunk=actions_per_chunk,
                                  threads=threads, motors=motors, can_interface=can_interface, dry_run=dry_run,
                                  cameras=parse_cameras(camera), out_dir=out)
        run_robot(bundle, options, console)
        return
    if not sim:
        raise KinRTError("say where to run: --sim for the simulated DIYRobot, --robot can0 (or virtual) for the real one")
    from kinrt_edge.sim.run import SimRunOptions, resolve_tasks, run_sim

    options = SimRunOptions(tasks=resolve_tasks(task), episodes=episodes, seed=seed, max_steps=max_steps,
                            control_hz=control_hz, actions_per_chunk=actions_per_chunk, realtime=realtime,
                            threads=threads, record=record, out_dir=out)
    run_sim(bundle, options, console)


@app.command("bench")
@clear_errors
def bench_cmd(
    sources: Optional[list[Path]] = typer.Argument(None, help="A checkpoint and/or bundles (fp32, int8); what is missing is made in the work folder."),
    preset: Optional[str] = typer.Option(None, help="Without sources: benchmark a random checkpoint of this preset (tiny, demo, paper)."),
    layers: Optional[int] = typer.Option(None, help="With --preset: reduce the depth (paper widths on a small machine)."),
    threads: int = typer.Option(2, min=1, help="Threads for every backend (ONNX Runtime intra-op, torch, the sgemm peak)."),
    iters: int = typer.Option(20, min=1, help="Timed rounds; each runs every backend once on the same observation."),
    warmup: int = typer.Option(3, min=0, help="Untimed rounds first."),
    backends: Optional[str] = typer.Option(None, help="Comma-separated subset of torch,ort,ort-int8 (default: all the sources allow)."),
    fidelity_samples: int = typer.Option(32, min=1, help="Observations for the fidelity figures (the timed ones count)."),
    steps: int = typer.Option(10, min=1, help="Euler steps when the bench exports the checkpoint itself."),
    work_dir: Optional[Path] = typer.Option(None, help="Keep made checkpoints/bundles here and reuse them (default: a temporary folder)."),
    full_depth: Optional[str] = typer.Option(None, help="Extrapolate to 'LAYERS,VIT_LAYERS' (default with --preset paper --layers: 18,27)."),
    probes: bool = typer.Option(True, help="Cold start and peak RSS in subprocesses (--no-probes skips them)."),
    spin: bool = typer.Option(False, help="Idle worker threads spin (each library's default) instead of blocking (the runtime's default), for every backend."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the whole report (schema: kinrt_edge/bench/schema.py)."),
):
    """Side-by-side CPU latency of torch eager, ONNX Runtime fp32 and int8: stages, peak, RSS, fidelity."""
    import json
    import os
    import tempfile

    from kinrt_edge.bench import report as bench_report
    from kinrt_edge.bench import runner, sources as bench_sources

    omp_wait_policy = runner.thread_wait_policy(spin)  # before anything loads torch
    wanted = None
    if backends:
        wanted = [b.strip() for b in backends.split(",") if b.strip()]
        unknown = sorted(set(wanted) - set(runner.BACKENDS))
        if unknown or not wanted:
            raise typer.BadParameter(f"--backends: unknown {unknown}; choose from {', '.join(runner.BACKENDS)}")
    depth = None
    if full_depth:
        try:
            depth = tuple(int(x) for x in full_depth.split(","))
            assert len(depth) == 2
        except (ValueError, AssertionError):
            raise typer.BadParameter(f"--full-depth {full_depth!r}: give 'LAYERS,VIT_LAYERS', e.g. 18,27") from None
    elif preset == "paper" and layers:
        depth = (18, 27)
    with tempfile.TemporaryDirectory(prefix="kinrt-bench-") as tmp, console.status("preparing") as status:
        paths = bench_sources.prepare(list(sources or []), wanted, work_dir or Path(tmp), preset, layers, steps,
                                      progress=status.update)
        spec = runner.BenchSpec(paths=paths, threads=threads, iters=iters, warmup=warmup, fidelity_samples=fidelity_samples,
                                steps=_bundle_steps(paths, steps), full_depth=depth, probes=probes,
                                spinning=spin, omp_wait_policy=omp_wait_policy)
        result = runner.run(spec, progress=status.update)
    bench_report.print_report(result, Console())
    if json_out:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        tmp_json = json_out.with_name(f".{json_out.name}.tmp")
        tmp_json.write_text(json.dumps(result, indent=2))
        os.replace(tmp_json, json_out)
        console.print(f"wrote {json_out}")


def _bundle_steps(paths: dict, default: int) -> int:
    """The torch backend runs as many Euler steps as the bundles it is compared with."""
    from kinrt_edge.bundle import read_manifest

    bundle = paths.get("ort") or paths.get("ort-int8")
    return read_manifest(bundle).steps if bundle else default


def main() -> None:  # python -m kinrt_edge.cli
    app()


if __name__ == "__main__":
    sys.exit(main())
