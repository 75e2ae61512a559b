"""The `kinrt-edge` command line (typer): the edge commands, plus the training side's through entry points.

Each command is a thin wrapper: parse options, call the module that owns the work, print with
rich, turn a KinRTError into one clear message and exit 1. The training-side commands
(init-checkpoint, cluster, train, export) are added by whatever package registers the
`kinrt_edge.commands` entry point (`export/`), never imported from here (`kinrt_edge/plugins.py`).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.markup import escape

from kinrt_edge import __version__, plugins
from kinrt_edge.cli_support import (
    CanInterface,
    PresetName,
    ServeProtocol,
    ServeUnits,
    check_output_file,
    check_output_folder,
    chunk_execution_flags,
    clear_errors,
    console,
    cores,
    flag_group,
    shorten,
    task_list,
    thread_count,
)
from kinrt_edge.core.api_key import API_KEY_ENV
from kinrt_edge.core.errors import BundleError, KinRTError
from kinrt_edge.core.tasks import TASK_NAMES
from kinrt_edge.runtime.chunk_execution import ChunkExecution
from kinrt_edge.serving.read_budget import DEFAULT_MAX_MESSAGE_BYTES, DEFAULT_READ_BYTES_PER_S, MIB

app = typer.Typer(
    add_completion=False, no_args_is_help=True, help="kinrt-edge: export, verify, run and benchmark KinRT policies on the DIYRobot."
)
TASK_HELP = f"{', '.join(TASK_NAMES)}; several comma-separated, or all."


def _show_version(value: bool) -> None:
    if value:
        typer.echo(f"kinrt-edge {__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    version: bool = typer.Option(False, "--version", callback=_show_version, is_eager=True, help="Print the version and exit."),
) -> None:
    pass


@app.command()
@clear_errors
def collect(
    task: str = typer.Option("all", callback=task_list, help=f"Tasks to record: {TASK_HELP}"),
    episodes: int = typer.Option(100, min=1, help="Successful demonstrations wanted per task."),
    output: Path = typer.Option(Path("data"), "-o", "--output", help="Dataset folder (resumes a compatible one)."),
    image_size: int = typer.Option(64, min=8, help="Camera images are rendered at this size (the model's)."),
    seed: int = typer.Option(0, min=0, help="First episode seed; episodes use seed, seed+1, ..."),
    control_hz: float = typer.Option(20.0, min=1.0, help="Control rate the frames are recorded at."),
    keep_failed: bool = typer.Option(False, help="Also store failed episodes (flagged; the loader hides them)."),
    dataset_format: str = typer.Option(
        "kinrt", "--format", help="kinrt (dataset.json + .npz, resumable) or lerobot (LeRobot v3.0: parquet + H.264 mp4, a new folder)."
    ),
    force: bool = typer.Option(
        False, help="Replace a dataset of this --format at -o (once the new one is complete). Any other file or folder is refused."
    ),
    prompts: str = typer.Option(
        "paraphrases",
        help="paraphrases (each episode one of its task's DIYRobot paraphrases, in turn by seed) or canonical (the task's own).",
    ),
    from_approach: float = typer.Option(
        0.0,
        min=0.0,
        max=1.0,
        help="Share of the episodes (drawn per seed) that start where `run --robot`'s approach leaves the arms: "
        "home, each joint off it within the approach's settle tolerance.",
    ),
) -> None:
    """Record scripted-expert demonstrations in the MuJoCo sim: cameras, joint state, commanded targets."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from kinrt_edge.core.tasks import PROMPT_CHOICES, resolve_tasks
    from kinrt_edge.sim import collect as collection

    tasks = resolve_tasks(task)
    if dataset_format not in collection.FORMATS:
        raise KinRTError(f"--format {shorten(dataset_format)!r}: choose one of {', '.join(collection.FORMATS)}")
    if prompts not in PROMPT_CHOICES:
        raise KinRTError(f"--prompts {shorten(prompts)!r}: choose one of {', '.join(PROMPT_CHOICES)}")
    replace = collection.check_collect_output(output, dataset_format, force)  # never another kind of file or folder
    check_output_folder(output, "--output")  # before the first episode is recorded
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(), console=console) as progress:
        bars = {name: progress.add_task(name, total=episodes) for name in tasks}

        def show(name, episode, tally):
            progress.update(
                bars[name], completed=min(tally.kept, episodes), description=f"{name} (expert {tally.successes}/{tally.attempts} ok)"
            )

        tallies = collection.collect(
            output,
            tasks,
            episodes,
            image_size=image_size,
            seed=seed,
            control_hz=control_hz,
            keep_failed=keep_failed,
            on_episode=show,
            dataset_format=dataset_format,
            replace=replace,
            prompts=prompts,
            from_approach=from_approach,
        )
    for name, tally in tallies.items():
        if tally.kept < episodes:
            console.print(
                f"[yellow]warning:[/] {escape(name)}: only {tally.kept} of {episodes} episodes succeeded after {tally.attempts} attempts"
            )
    Console().print(escape(f"wrote {output}: " + ", ".join(f"{n} {t.kept}" for n, t in tallies.items())))


@app.command("check")
@clear_errors
def check(
    bundle: Path = typer.Argument(..., help="Bundle folder."),
    threads: Optional[int] = typer.Option(None, min=1, callback=thread_count, help="ONNX Runtime intra-op threads (default: all cores)."),
    provider: list[str] = typer.Option([], help="ONNX Runtime execution provider(s), e.g. CUDAExecutionProvider."),
):
    """Verify a bundle (version, sha256 of every file, graph IO) and run one chunk on a synthetic observation."""
    import numpy as np
    from rich.table import Table

    from kinrt_edge.runtime.policy import Policy

    policy = Policy.load(bundle, threads=threads, providers=provider or None)
    m = policy.manifest
    rng = np.random.default_rng(0)
    images = {name: rng.integers(0, 256, (480, 640, 3), dtype=np.uint8) for name in m.camera_names}
    state = policy.state_stats.mean.astype(np.float32)
    out = policy.infer(images, "pick box", state, seed=0)
    outputs = {"actions": out.actions, "normalized actions": out.normalized_actions, "router probs": out.router_probs}
    bad = [f"{name} {int((~np.isfinite(v)).sum())} of {np.size(v)}" for name, v in outputs.items() if not np.isfinite(v).all()]
    if bad:  # a NaN weight still loads and runs: the chunk must be finite for the bundle to pass
        raise BundleError(f"{shorten(bundle)}: outputs are not finite (NaN/inf in {', '.join(bad)}); its weights are broken, re-export it")
    table = Table(title=f"{escape(str(bundle))}: verified, {m.num_experts} experts, H={m.horizon}, D={m.action_dim}, T={m.steps}")
    table.add_column("stage")
    table.add_column("ms", justify="right")
    for stage, ms in out.timings_ms.items():
        table.add_row(stage, f"{ms:.2f}")
    Console().print(table)
    probs = " ".join(f"{p:.3f}" for p in out.router_probs)
    Console().print(
        f"expert {out.expert} (router probs {probs}); actions {out.actions.shape}, finite: {bool(np.isfinite(out.actions).all())}"
    )
    if policy.integer_form is not None:  # the manifest names the method; the form is this CPU's (runtime/kernel_forms.py)
        Console().print(f"{m.quantization} integer products: {escape(policy.integer_form.describe())}")


@app.command("eval")
@clear_errors
@chunk_execution_flags
def eval_cmd(
    bundles: Optional[list[Path]] = typer.Argument(None, help="Bundles to evaluate on the same seeds (default: the embedded one)."),
    task: str = typer.Option("all", callback=task_list, help=f"Tasks to evaluate: {TASK_HELP}"),
    episodes: int = typer.Option(10, min=1, help="Episodes per task."),
    seed: int = typer.Option(10_000, min=0, help="First seed (keep it away from the training seeds)."),
    max_steps: Optional[int] = typer.Option(None, min=1, help="Control steps per episode (default: the task's budget)."),
    chunks: ChunkExecution = ChunkExecution(),  # its flags: cli_support.CHUNK_FLAGS
    data: Optional[Path] = typer.Option(None, help="Held-out demonstrations for router accuracy."),
    labels: Optional[Path] = typer.Option(None, help="labels.npz whose clustering labels --data."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the report as JSON."),
    torch_checkpoint: Optional[Path] = typer.Option(
        None, "--torch", help="Run this checkpoint's torch policy instead (needs the training extra), with the bundle's manifest."
    ),
    out: Path = typer.Option(Path("runs/eval"), help="Folder for the episode summaries."),
    threads: Optional[int] = typer.Option(
        None,
        min=1,
        callback=thread_count,
        help="ONNX Runtime (or torch) intra-op threads (default: all cores; 1 per worker with --jobs or Ray).",
    ),
    jobs: Optional[int] = typer.Option(
        None, "--jobs", min=1, help="Worker processes playing episodes at once (default: 1, this process; with --ray: all cores)."
    ),
    ray: bool = typer.Option(False, "--ray", help="Play the episodes as Ray tasks on a local Ray with --jobs workers (the ray extra)."),
    ray_address: Optional[str] = typer.Option(
        None,
        "--ray-address",
        help="Play them on the Ray cluster at HOST:PORT (or auto); the bundle must be at the same path on every node.",
    ),
):
    """Success per task and on average in the MuJoCo sim (the paper's table), experts per task, router accuracy; JSON output."""
    from kinrt_edge.core.tasks import resolve_tasks
    from kinrt_edge.sim.episode_pool import EpisodeWorkers
    from kinrt_edge.sim.evaluate import evaluate, save_report
    from kinrt_edge.sim.run import SimRunOptions

    check_output_folder(out, "--out")  # before the episodes, not after them
    if json_out:
        check_output_file(json_out, "--json")
    options = SimRunOptions(
        tasks=resolve_tasks(task),
        episodes=episodes,
        seed=seed,
        max_steps=max_steps,
        chunks=chunks,
        realtime=False,
        threads=threads,
        out_dir=out,
    )
    workers = EpisodeWorkers(count=jobs or (cores() if ray else 1), ray=ray, ray_address=ray_address)
    report = evaluate(
        bundles or [None], options, console, data_dir=data, labels_path=labels, torch_checkpoint=torch_checkpoint, workers=workers
    )
    if json_out:
        save_report(json_out, report)
        console.print(f"wrote {escape(str(json_out))}")


# `run --robot`'s own flags, named after the RobotRunOptions fields they fill: field -> (type, option).
ROBOT_FLAGS = {
    "motors": (
        Optional[Path],
        lambda: typer.Option(
            None, help="Robot: motor table TOML (default: firmware_bridge/diyrobot.toml for diyrobot, else firmware_bridge/motors.toml)."
        ),
    ),
    "calibration": (
        Optional[Path],
        lambda: typer.Option(
            None,
            help="Robot: calibration file from kinrt-edge calibrate (default: $KINRT_EDGE_CALIBRATION_DIR or "
            "~/.config/kinrt-edge/calibration, <table name>.toml). A table that needs one (diyrobot.toml) is never enabled "
            "without it; --dry-run reads feedback without enabling anything.",
        ),
    ),
    "can_interface": (CanInterface, lambda: typer.Option("socketcan", help="Robot: python-can interface carrying the --robot channel.")),
    "dry_run": (bool, lambda: typer.Option(False, "--dry-run", help="Robot: compute and log every command without enabling the motors.")),
    "cameras": (
        Optional[list[str]],
        lambda: typer.Option(
            None,
            "--camera",
            help="Robot: NAME=SOURCE per camera (NAME a policy view or the DIYRobot's cam_high/cam_left_wrist/cam_right_wrist): "
            "a device index or path (/dev/diyrobot/camera-overhead, /dev/v4l/by-id/...; 640x480 at 30 fps), a video file, "
            "an image folder or 'synthetic'.",
        ),
    ),
    "channels": (
        Optional[list[str]],
        lambda: typer.Option(
            None,
            "--channel",
            help="Robot: NAME=DEVICE per motor-table channel, replacing the table's device for it "
            "(e.g. left=/dev/ttyUSB0 for firmware_bridge/diyrobot.toml); repeatable.",
        ),
    ),
    "policy": (
        Optional[str],
        lambda: typer.Option(
            None,
            "--policy",
            help="Robot: run the inference on a policy server, ws://HOST:PORT (kinrt-edge serve, or openpi's: then --bundle names "
            "the bundle it serves); executor, safety layer and bridge stay here.",
        ),
    ),
    "policy_timeout_s": (
        float,
        lambda: typer.Option(
            2.0,
            "--policy-timeout",
            min=0.05,
            help="Robot with --policy: seconds a server answer may take before the robot is stopped and parked.",
        ),
    ),
    "api_key": (
        Optional[str],
        lambda: typer.Option(
            None, envvar=API_KEY_ENV, show_envvar=True, help="Robot with --policy: the server's API key (kinrt-edge serve --api-key)."
        ),
    ),
    "start_pose": (
        str,
        lambda: typer.Option(
            "bundle",
            help="Robot: where the arms go before the policy's first chunk: 'bundle' (the pose its demonstrations start from; "
            "the URDF home pose when the bundle records none), 'rest' (the motor table's), or a JSON file of the 14 joints.",
        ),
    ),
    "max_rejected_chunks": (
        int,
        lambda: typer.Option(
            3, min=1, help="End an episode after this many chunks in a row rejected by the safety layer, with its reason."
        ),
    ),
}


@app.command("run")
@clear_errors
@chunk_execution_flags
@flag_group("hardware", ROBOT_FLAGS, dict)
def run(
    sim: bool = typer.Option(False, "--sim", help="Run on the simulated DIYRobot (MuJoCo, headless)."),
    bundle: Optional[Path] = typer.Option(None, help="Policy bundle (default: the embedded one)."),
    task: str = typer.Option("all", callback=task_list, help=f"Sim: the tasks to run: {TASK_HELP} Robot: one task names the prompt."),
    episodes: int = typer.Option(1, min=1, help="Episodes per task; seeds seed, seed+1, ..."),
    seed: int = typer.Option(0, min=0, help="First episode seed (scene randomization and policy noise)."),
    max_steps: Optional[int] = typer.Option(None, min=1, help="Control steps per episode (default: the task's budget)."),
    record: Optional[Path] = typer.Option(None, help="Write a video (.mp4) of the camera views side by side."),
    control_hz: Optional[float] = typer.Option(
        None,
        min=0.1,
        help="Control rate; must match the bundle's (sim default: the bundle's; robot: the motor table's [bus] control_hz, which this must equal).",
    ),
    out: Path = typer.Option(Path("runs"), help="Folder for the episode summary JSON files."),
    chunks: ChunkExecution = ChunkExecution(),  # its flags: cli_support.CHUNK_FLAGS
    threads: Optional[int] = typer.Option(None, min=1, callback=thread_count, help="ONNX Runtime intra-op threads (default: all cores)."),
    realtime: bool = typer.Option(True, "--realtime/--fast", help="Sim: pace ticks like the robot, or run flat out."),
    prompt: Optional[str] = typer.Option(
        None,
        help="The instruction sent for every task (default: the task's prompt: the one the bundle's manifest lists for it, "
        "else the DIYRobot's). Robot: without it, --task must name one task.",
    ),
    robot: Optional[str] = typer.Option(
        None,
        "--robot",
        help="Run on the DIYRobot over CAN: 'diyrobot' (the real robot: firmware_bridge/diyrobot.toml, its channels and its "
        "calibration), a channel (can0), or 'virtual' for in-process virtual motors.",
    ),
    hardware: dict = None,  # ROBOT_FLAGS: RobotRunOptions' own fields, one flag each
):
    """Run a policy in closed loop: cameras -> runtime -> safety -> actuators, chunk after chunk."""
    if hardware["policy"] is not None and robot is None:
        raise KinRTError("--policy ws://HOST:PORT drives the robot (--robot ...); the sim runs its bundle here")
    if sim and robot is not None:
        raise KinRTError("choose one: --sim or --robot")
    if not sim and robot is None:
        raise KinRTError("say where to run: --sim for the simulated DIYRobot, --robot can0 (or virtual) for the real one")
    episode = dict(episodes=episodes, seed=seed, max_steps=max_steps, control_hz=control_hz, chunks=chunks, threads=threads, out_dir=out)
    if sim:
        _run_sim(bundle, task, prompt, record, realtime, episode)
    else:
        _run_robot(bundle, robot, task, prompt, episode, hardware)


def _run_sim(bundle: Optional[Path], task: str, prompt: Optional[str], record: Optional[Path], realtime: bool, episode: dict) -> None:
    """`run --sim`: ``episode`` holds the options sim and robot share (episodes, seeds, steps, rate, chunks, threads, out)."""
    from kinrt_edge.core.tasks import resolve_tasks
    from kinrt_edge.sim.run import SimRunOptions, run_sim

    if record is not None:
        check_output_file(record, "--record", suffix=".mp4")
    check_output_folder(episode["out_dir"], "--out")
    options = SimRunOptions(tasks=resolve_tasks(task), **episode, realtime=realtime, record=record, prompt=prompt)
    run_sim(bundle, options, console)


def _run_robot(bundle: Optional[Path], robot: str, task: str, prompt: Optional[str], episode: dict, hardware: dict) -> None:
    """`run --robot`: ``episode`` as for the sim; ``hardware``: the ROBOT_FLAGS, by RobotRunOptions field."""
    from kinrt_edge.robot.run import RobotRunOptions, parse_cameras, parse_channels, resolve_prompt, run_robot

    check_output_folder(episode["out_dir"], "--out")  # before the motors are enabled, not after the episode
    parsed = {"cameras": parse_cameras(hardware["cameras"]), "channels": parse_channels(hardware["channels"])}
    options = RobotRunOptions(robot=robot, prompt=resolve_prompt(prompt, task, bundle), **episode, **(hardware | parsed))
    run_robot(bundle, options, console)


@app.command("serve")
@clear_errors
def serve_cmd(
    bundle: Optional[Path] = typer.Argument(None, help="Bundle folder (default: the embedded one)."),
    host: str = typer.Option(
        "127.0.0.1",
        help="Address to listen on: 127.0.0.1 this machine only; 0.0.0.0 every interface (as openpi's server; give --api-key).",
    ),
    port: int = typer.Option(8000, min=0, max=65535, help="TCP port (8000 as openpi; 0 picks a free one)."),
    protocol: ServeProtocol = typer.Option(
        "openpi", help="openpi: openpi's websocket protocol (msgpack-numpy); diyrobot-tcp: the DIYRobot's 4-byte length + JSON."
    ),
    units: ServeUnits = typer.Option(
        "rad",
        help="The client's units, whatever the bundle's: rad (radians, grippers in metres) or deg (the DIYRobot's: degrees, "
        "grippers as motor angle in degrees, through --motors' gripper scale).",
    ),
    motors: Optional[Path] = typer.Option(
        None, help="Motor table whose gripper scale maps finger travel to motor angle (default: the shipped one)."
    ),
    threads: Optional[int] = typer.Option(None, min=1, callback=thread_count, help="ONNX Runtime intra-op threads (default: all cores)."),
    api_key: Optional[str] = typer.Option(
        None,
        envvar=API_KEY_ENV,
        show_envvar=True,
        help="Clients must give this key: openpi's header 'Authorization: Api-Key KEY' (openpi-client's api_key=), or the "
        'TCP protocol\'s first message {"cmd": "auth", "api_key": KEY}.',
    ),
    max_message_mib: float = typer.Option(
        DEFAULT_MAX_MESSAGE_BYTES / MIB, min=0.0625, help="Largest request in MiB; a larger one is refused at its header."
    ),
    read_mib_per_s: float = typer.Option(
        DEFAULT_READ_BYTES_PER_S / MIB,
        min=0.0625,
        help="MiB per second the server reads from one client past one largest request; a faster client is slowed, so "
        "no client can keep the server busy receiving.",
    ),
):
    """Serve a policy to remote robots: openpi's websocket protocol (an unmodified openpi-client works) or the DIYRobot's TCP one."""
    from kinrt_edge.serving.serve import ServeOptions, serve

    limits = {"max_message_bytes": int(max_message_mib * MIB), "read_bytes_per_s": read_mib_per_s * MIB}
    options = ServeOptions(host=host, port=port, protocol=protocol, units=units, motors=motors, threads=threads, api_key=api_key, **limits)
    serve(bundle, options, console)


@app.command("calibrate")
@clear_errors
def calibrate_cmd(
    robot: str = typer.Option(
        ..., "--robot", help="'diyrobot' (the real robot, firmware_bridge/diyrobot.toml), a CAN channel, or 'virtual'."
    ),
    motors: Optional[Path] = typer.Option(None, help="Motor table TOML (default: the robot's, as for run)."),
    channel: Optional[list[str]] = typer.Option(None, help="NAME=DEVICE per motor-table channel (e.g. left=/dev/ttyUSB0); repeatable."),
    can_interface: CanInterface = typer.Option("socketcan", help="python-can interface carrying the --robot channel."),
    seconds: float = typer.Option(20.0, min=0.1, help="Time to move every joint by hand through its full range."),
    rest_seconds: float = typer.Option(2.0, min=0.0, help="Time the robot is read in its rest pose (it must not move)."),
    output: Optional[Path] = typer.Option(
        None, "-o", "--output", help="Calibration file (default: $KINRT_EDGE_CALIBRATION_DIR or ~/.config/kinrt-edge/calibration)."
    ),
    yes: bool = typer.Option(False, "--yes", help="Run on the timers only, without waiting for Enter (also when stdin is no terminal)."),
):
    """Calibrate a robot by hand, motors disabled: its rest pose, then every joint through its range; writes the calibration file."""
    from kinrt_edge.robot.calibrate import CalibrateOptions, run_calibration
    from kinrt_edge.robot.run import parse_channels

    if output is not None:
        check_output_file(output, "--output", suffix=".toml")  # before the motors are read, not after the sweep
    interactive = sys.stdin.isatty() and not yes
    options = CalibrateOptions(
        robot=robot,
        motors=motors,
        channels=parse_channels(channel),
        can_interface=can_interface,
        seconds=seconds,
        rest_seconds=rest_seconds,
        output=output,
        prompt=console.input if interactive else None,
    )
    run_calibration(options, console)


@app.command("bench")
@clear_errors
def bench_cmd(
    sources: Optional[list[Path]] = typer.Argument(
        None, help="A checkpoint and/or bundles (fp32, int8); what is missing is made in the work folder."
    ),
    preset: Optional[PresetName] = typer.Option(None, help="Without sources: benchmark a random checkpoint of this preset."),
    layers: Optional[int] = typer.Option(None, min=1, help="With --preset: reduce the depth (paper widths on a small machine)."),
    threads: int = typer.Option(
        min(2, cores()), min=1, callback=thread_count, help="Threads for every backend (ONNX Runtime intra-op, torch, the sgemm peak)."
    ),
    iters: int = typer.Option(20, min=1, help="Timed rounds; each runs every backend once on the same observation."),
    warmup: int = typer.Option(3, min=0, help="Untimed rounds first."),
    backends: Optional[str] = typer.Option(None, help="Comma-separated subset of torch,ort,ort-int8 (default: all the sources allow)."),
    quantize: Optional[str] = typer.Option(
        None,
        help="Also time these `export --quantize` methods, comma-separated (e.g. int8-tokens,int8), each as backend ort-METHOD "
        "beside ort in the same rounds, with its ratio ort/ort-METHOD and fidelity against ort (variants made in the work folder).",
    ),
    fidelity_samples: int = typer.Option(32, min=1, help="Observations for the fidelity figures (the timed ones count)."),
    steps: int = typer.Option(10, min=1, help="Euler steps when the bench exports the checkpoint itself."),
    work_dir: Optional[Path] = typer.Option(None, help="Keep made checkpoints/bundles here and reuse them (default: a temporary folder)."),
    full_depth: Optional[str] = typer.Option(
        None, help="Extrapolate to 'LAYERS,VIT_LAYERS' (default with --preset paper --layers: 18,27)."
    ),
    probes: bool = typer.Option(True, help="Cold start and peak RSS in subprocesses (--no-probes skips them)."),
    spin: bool = typer.Option(
        False,
        help="ONNX Runtime's idle threads spin (its default) instead of blocking (the runtime's default); torch's: --torch-policies.",
    ),
    torch_policies: Optional[str] = typer.Option(
        None,
        help="torch thread policies to measure, each in its own process, comma-separated: passive (OMP_WAIT_POLICY=PASSIVE), "
        "default (libgomp's), single (1 thread); default: all three. torch's figures and ratios are the fastest's.",
    ),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the whole report (schema: kinrt_edge/bench/schema.py)."),
):
    """Side-by-side CPU latency of torch eager, ONNX Runtime fp32 and int8 (and --quantize's): stages, peak, RSS, fidelity."""
    import tempfile

    from kinrt_edge.bench import backend_sources as bench_sources
    from kinrt_edge.bench import report as bench_report
    from kinrt_edge.bench import runner
    from kinrt_edge.core.fsio import write_json

    if json_out:
        check_output_file(json_out, "--json")  # before the benchmark, not after it
    omp_wait_policy = runner.thread_wait_policy(spin)  # before anything loads torch
    measured_policies = runner.parse_torch_policies(torch_policies)  # refused before anything is made or run
    wanted = _bench_backends(backends, runner.DEFAULT_BACKENDS)
    variants = runner.parse_quantize(quantize)  # an unknown method: refused before anything is made
    depth = _full_depth(full_depth, preset, layers)
    with tempfile.TemporaryDirectory(prefix="kinrt-bench-") as tmp, console.status("preparing") as status:
        paths = bench_sources.prepare(
            list(sources or []), wanted, work_dir or Path(tmp), preset, layers, steps, progress=status.update, quantize=variants
        )
        spec = runner.BenchSpec(
            paths=paths,
            threads=threads,
            iters=iters,
            warmup=warmup,
            fidelity_samples=fidelity_samples,
            steps=_bundle_steps(paths, steps),
            full_depth=depth,
            probes=probes,
            spinning=spin,
            omp_wait_policy=omp_wait_policy,
            torch_policies=measured_policies,
        )
        result = runner.run(spec, progress=status.update)
    bench_report.print_report(result, Console())
    if json_out:
        write_json(json_out, result)
        console.print(f"wrote {escape(str(json_out))}")


def _bench_backends(spec: Optional[str], known: tuple[str, ...]) -> Optional[list[str]]:
    """`--backends torch,ort`: the names, each a known backend; None: all the sources allow."""
    if not spec:
        return None
    wanted = [b.strip() for b in spec.split(",") if b.strip()]
    unknown = sorted(set(wanted) - set(known))
    if unknown or not wanted:
        raise typer.BadParameter(f"--backends: unknown {unknown}; choose from {', '.join(known)}")
    return wanted


def _full_depth(spec: Optional[str], preset: Optional[str], layers: Optional[int]) -> Optional[tuple[int, int]]:
    """`--full-depth LAYERS,VIT_LAYERS` to extrapolate to; the paper's depth for a reduced `--preset paper --layers`."""
    if spec:
        parts = spec.split(",")
        if len(parts) != 2 or not all(p.strip().isdigit() and int(p) > 0 for p in parts):
            raise typer.BadParameter(f"--full-depth {spec!r}: give 'LAYERS,VIT_LAYERS', e.g. 18,27")
        return int(parts[0]), int(parts[1])
    return (18, 27) if preset == "paper" and layers else None


def _bundle_steps(paths: dict, default: int) -> int:
    """The torch backend runs as many Euler steps as the bundles it is compared with."""
    from kinrt_edge.core.manifest import read_manifest

    bundle = next((path for name, path in paths.items() if name != "torch"), None)
    return read_manifest(bundle).steps if bundle else default


plugins.register_commands(app)  # init-checkpoint, cluster, train, export: from the training side


def main() -> None:  # python -m kinrt_edge.cli
    app()


if __name__ == "__main__":
    sys.exit(main())
