"""``kinrt-edge run --robot CHANNEL|virtual``: the policy in closed loop on the DIYRobot over CAN.

The same chunk executor as ``run --sim`` (cameras -> runtime -> safety ->
bridge), always paced in real time. ``--robot virtual`` drives virtual motors of
the table's family (Damiao or RobStride, one virtual bus per channel) in-process
with synthetic (or replayed) camera frames; ``--channel NAME=DEVICE`` moves a table
channel onto another device (``left=/dev/ttyUSB0``) without editing the table; ``--dry-run``
computes and logs every command without enabling a motor. ``--robot diyrobot`` is the real DIYRobot: the
shipped ``firmware_bridge/diyrobot.toml``, its channels and its calibration (``calibration_store``); a table that
needs a calibration is refused before anything opens when none is found, except for a dry run. Whatever ends the
run (its last episode, Ctrl-C, a watchdog trip, an error), the robot is
parked and disabled, or damped then disabled after a fault, and the episode
summaries written so far stay on disk.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.markup import escape

from firmware_bridge.calibration import apply_calibration
from firmware_bridge.errors import MotorTableError
from firmware_bridge.motor_table import MotorTable
from kinrt_edge.core import tasks
from kinrt_edge.core.errors import ConfigError
from kinrt_edge.core.fsio import atomic_write, write_json
from kinrt_edge.core.joints import CAMERA_ALIASES, JOINT_NAMES
from kinrt_edge.core.manifest import read_manifest
from kinrt_edge.core.text import shorten
from kinrt_edge.core.units import UnitConversion, with_robot_units
from kinrt_edge.robot.approach import SETTLE_S, check_goal, load_start_pose, plan_approach, run_approach
from kinrt_edge.robot.calibration_store import resolve_calibration, robot_table_path
from kinrt_edge.robot.can_robot import CanRobot
from kinrt_edge.robot.control_rate import resolve_control_hz
from kinrt_edge.robot.motor_limits import load_motor_table
from kinrt_edge.runtime.bundle import resolve_bundle
from kinrt_edge.runtime.chunk_execution import ChunkExecution
from kinrt_edge.runtime.executor import ChunkExecutor
from kinrt_edge.runtime.policy import Policy
from kinrt_edge.runtime.remote_policy import RemotePolicy
from kinrt_edge.safety import SafetyLayer

DEFAULT_MAX_STEPS = 400


@dataclass(frozen=True)
class RobotRunOptions:
    robot: str  # a CAN channel (can0) or "virtual"
    prompt: str
    episodes: int = 1
    seed: int = 0
    max_steps: int | None = None
    control_hz: float | None = None  # --control-hz: must equal the table's [bus] control_hz (control_rate.py); None: the table's
    chunks: ChunkExecution = ChunkExecution()  # how chunks are executed, passed whole to the executor (always in real time)
    threads: int | None = None
    motors: Path | None = None  # motor table (default: the shipped one)
    can_interface: str = "socketcan"
    dry_run: bool = False
    cameras: dict[str, str] = field(default_factory=dict)  # name -> source; empty: the robot's defaults
    channels: dict[str, str] = field(default_factory=dict)  # table channel -> device (--channel), replacing the table's
    calibration: Path | None = None  # default: the table's default calibration file (calibration_store), when it needs one
    max_image_age_ms: float = 200.0
    out_dir: Path = Path("runs")
    policy: str | None = None  # ws://HOST:PORT: inference on a policy server (kinrt-edge serve, openpi's); None: the bundle here
    policy_timeout_s: float = 2.0  # a remote answer later than this stops and parks the robot
    api_key: str | None = None  # the policy server's (kinrt_edge/core/api_key.py)
    start_pose: str = "bundle"  # where the approach takes the arms before each episode: bundle, rest or a JSON file
    max_rejected_chunks: int | None = 3  # rejected chunks in a row that end an episode (None: never)


def parse_cameras(specs: list[str] | None) -> dict[str, str]:
    """``["base_0_rgb=0", "cam_left_wrist=/dev/diyrobot/camera-left-wrist"]`` -> {policy camera name: source}.
    The DIYRobot's own names (``cam_high``, ``cam_left_wrist``, ``cam_right_wrist``) stand for the policy's views."""
    cameras = {}
    for spec in specs or []:
        name, sep, source = spec.partition("=")
        if not sep or not name or not source:
            raise ConfigError(
                f"--camera takes NAME=SOURCE (a device index, video file, image folder or 'synthetic'), got {repr(shorten(spec))}"
            )
        name = CAMERA_ALIASES.get(name.strip(), name.strip())
        if name in cameras:
            raise ConfigError(f"--camera {name} is given twice (an alias and its name count as the same camera)")
        cameras[name] = source.strip()
    return cameras


def parse_channels(specs: list[str] | None) -> dict[str, str]:
    """``["left=/dev/ttyUSB0"]`` -> {table channel: device}; the names are checked against the table when it loads."""
    channels: dict[str, str] = {}
    for spec in specs or []:
        name, sep, device = spec.partition("=")
        name, device = name.strip(), device.strip()
        if not sep or not name or not device:
            raise ConfigError(f"--channel takes NAME=DEVICE (a channel of the motor table and its device), got {repr(shorten(spec))}")
        if name in channels:
            raise ConfigError(f"--channel {name} is given twice")
        channels[name] = device
    return channels


def load_robot_table(motors: Path | None, channels: dict[str, str] | None = None) -> MotorTable:
    """The motor table, checked against the URDF, with ``--channel`` devices applied (unknown channels refused)."""
    table = load_motor_table(motors)
    if not channels:
        return table
    try:
        return table.with_devices(channels)
    except MotorTableError as err:
        raise ConfigError(f"--channel: {err}") from None


def check_prompt(prompt: object) -> str:
    """The instruction must be real text: never None (it would become the text 'None') nor blank."""
    if not isinstance(prompt, str):
        raise ConfigError(f"the robot needs an instruction: the prompt must be text, got {type(prompt).__name__}")
    if not prompt.strip():
        raise ConfigError(f"the prompt is empty ({repr(shorten(prompt))}); give the instruction as --prompt TEXT")
    return prompt


def check_prompt_fits(prompt: str, policy: Policy) -> None:
    """Refuse a prompt the policy's tokenizer cannot take, as it would on the first chunk with the motors enabled."""
    # The policy's own template and state, at the longest state: a SentencePiece prompt writes the state in digits,
    # so its length depends on the state's value (the word tokenizer's does not).
    manifest = policy.manifest
    if manifest.tokenizer.length(prompt, manifest.prompt_state_tokens) > manifest.max_tokens:
        raise ConfigError(
            f"the prompt {repr(shorten(prompt))} ({len(prompt)} characters) does not fit the policy: it takes at most "
            f"{manifest.max_tokens} tokens with the template and state; shorten it"
        )


def resolve_prompt(prompt: str | None, task: str, bundle: Path | None = None) -> str:
    """The instruction: ``--prompt``, or the prompt of ``--task`` when it names one sim task: the one ``bundle``
    (None: the embedded one) was trained with for that task when its manifest lists it, else the DIYRobot's."""
    if prompt is not None:  # given, even empty: checked as given, never replaced by the task's
        return check_prompt(prompt)
    names = tasks.resolve_tasks(task)
    if len(names) != 1:
        raise ConfigError("the robot needs an instruction: give --prompt TEXT (or --task with a single task name)")
    # only the manifest is read here; run_robot verifies the whole bundle before the robot opens
    return tasks.prompt_for(names[0], read_manifest(resolve_bundle(bundle)).task_prompts)


def run_robot(bundle: Path | None, options: RobotRunOptions, console: Console | None = None) -> list[dict]:
    """Run the episodes; return their summaries (also written as JSON under ``out_dir``)."""
    console = console or Console(stderr=True)
    # Every input is checked before the robot opens: nothing may fail once the motors are enabled.
    prompt = check_prompt(options.prompt)
    # The table and its calibration first: a robot that may not be enabled is refused before the policy loads.
    table = load_robot_table(robot_table_path(options.robot, options.motors), options.channels)  # checked against the URDF
    calibration = resolve_calibration(table, options.robot, options.calibration, dry_run=options.dry_run)
    # the table as the robot runs it: a calibration's gripper scale and zero map a degree bundle's motor angles
    robot_table = table if calibration is None else apply_calibration(table, calibration)
    if options.policy is None:
        bundle_dir = resolve_bundle(bundle)
        policy = Policy.load(bundle_dir, threads=options.threads)
        check_prompt_fits(prompt, policy)
        policy = with_robot_units(policy, robot_table)  # a bundle trained in degrees takes and returns robot units here
    else:
        bundle_dir = None if bundle is None else resolve_bundle(bundle)
        policy = open_remote_policy(options, prompt, None if bundle_dir is None else read_manifest(bundle_dir), robot_table)
    manifest = policy.manifest
    remote = options.policy is not None and policy.ours  # the rate a server's metadata says, else a bundle's here
    source = f"the policy server {options.policy}" if remote else f"the bundle {bundle_dir}"
    try:  # the robot's own rate and start pose; a policy that disagrees is refused before anything opens
        control_hz = resolve_control_hz(table, options.control_hz, manifest.control_hz, source, remote=remote)
        safety = SafetyLayer(control_hz)
        start_pose = resolve_start_pose(options.start_pose, manifest, robot_table, safety)
    except BaseException:
        _close_policy(policy)
        raise
    max_steps = options.max_steps or DEFAULT_MAX_STEPS
    mode = "dry run, motors stay disabled" if options.dry_run else "motors enabled"
    console.print(f"robot {escape(options.robot)}: opening ({mode}) at {control_hz:g} Hz")  # a channel name may hold [brackets]
    try:
        robot = CanRobot.open(
            options.robot,
            motors=table,
            can_interface=options.can_interface,
            control_hz=control_hz,
            dry_run=options.dry_run,
            cameras=options.cameras or None,
            image_size=manifest.image_size,
            max_image_age_s=options.max_image_age_ms * 1e-3,
            calibration=calibration,
        )
    except BaseException:
        _close_policy(policy)
        raise
    try:
        return _run_episodes(policy, robot, safety, start_pose, bundle_dir, prompt, table, control_hz, max_steps, options, console)
    finally:
        _close_policy(policy)


def open_remote_policy(options: RobotRunOptions, prompt: str, bundle_manifest, table: MotorTable) -> RemotePolicy:
    """Connect to the policy server and run one inference on a blank observation, so that an unreachable server, a
    policy that does not fit or a prompt it refuses is found before the robot opens, not with the motors enabled.
    ``table``: the robot's (calibrated) table, whose gripper scale converts a server's degrees."""
    policy = RemotePolicy(options.policy, options.policy_timeout_s, bundle_manifest, table=table, api_key=options.api_key)
    try:
        m = policy.manifest
        blank = {name: np.zeros((m.image_size, m.image_size, 3), np.uint8) for name in m.camera_names}
        policy.infer(blank, prompt, np.zeros(m.robot_dim, np.float32), seed=0)
    except BaseException:
        policy.close()
        raise
    return policy


def _close_policy(policy) -> None:
    close = getattr(policy, "close", None)  # a remote policy's connection; a local Policy holds nothing to close
    if close is not None:
        close()


def resolve_start_pose(spec: str, manifest, table: MotorTable, safety: SafetyLayer) -> tuple[np.ndarray, str]:
    """``--start-pose`` as (14,) joint positions and what they are, checked against the limits and collisions.
    A bundle's pose is in its units (a remote policy's manifest records none: the URDF home pose)."""
    recorded = getattr(manifest, "start_pose", None)
    if recorded is not None:
        recorded = UnitConversion.for_table(manifest.state_units, manifest.joint_names, table).to_robot(np.asarray(recorded))
    goal, what = load_start_pose(spec, recorded, table_rest_pose(table), safety.robot.home)
    check_goal(goal, safety, what)
    return goal, what


def table_rest_pose(table: MotorTable) -> np.ndarray:
    """The table's rest pose of the policy's joints, (14,) in JOINT_NAMES order (joint units)."""
    return np.array(table.rest_pose(JOINT_NAMES), float)


def _approach(robot, goal: np.ndarray, what: str, safety: SafetyLayer, dry_run: bool, console: Console, settle: bool = True) -> dict:
    """Bring the arms from where they are measured to ``goal`` (a dry run only prints the plan); its summary.
    ``settle``: hold until measured there (the start pose); the way back to rest ends in the bridge's own parking."""
    plan = plan_approach(robot.read_state(), goal, safety, what)
    peak = plan.peak_speed / safety.robot.velocity
    console.print(escape(plan.describe(safety.robot.velocity) if dry_run else plan.describe().splitlines()[0]))
    summary = {
        "to": what,
        "steps": len(plan.targets),
        "seconds": round(plan.duration_s, 3),
        "peak_speed_share": round(float(peak.max()), 4),
    }
    if not dry_run:
        reached = run_approach(robot, plan, safety, settle_s=SETTLE_S if settle else None)
        summary["reached_error"] = round(float(np.abs(reached - goal).max()), 5)
    return summary


def _run_episodes(policy, robot, safety, start_pose, bundle_dir, prompt, table, control_hz, max_steps, options, console) -> list[dict]:
    summaries: list[dict] = []
    run_summary = {
        "bundle": None if bundle_dir is None else str(bundle_dir),
        "robot": options.robot,
        "prompt": prompt,
        "episodes": summaries,
    }
    if options.policy is not None:
        run_summary["policy_server"] = options.policy
    run_summary["calibration"] = robot.bus.table.calibration
    if robot.bus.uncalibrated:  # a dry run without calibration: what it reads is not where the joints are
        run_summary["warnings"] = [f"{table.source} is not calibrated: joint positions are read with its placeholder zeros"]
        run_summary["warnings"] += robot.bus.warnings
        for warning in run_summary["warnings"]:
            console.print(f"[yellow]warning:[/] {escape(warning)}")
    try:
        with ChunkExecutor(
            policy,
            robot,
            safety,
            control_hz=control_hz,
            chunks=options.chunks,
            max_rejected_chunks=options.max_rejected_chunks,
            realtime=True,
        ) as executor:
            for episode in range(options.episodes):
                seed = options.seed + episode
                robot.take_trace()  # what went out before this episode's approach is not its own
                approach = _approach(robot, *start_pose, safety, options.dry_run, console)
                approach_trace = robot.take_trace()
                stats = executor.run_episode(prompt, max_steps, seed=seed)
                _write_trace(options.out_dir / f"robot_episode{episode}.npz", approach_trace, robot.take_trace())
                summary = {
                    "robot": options.robot,
                    "prompt": prompt,
                    "episode": episode,
                    "seed": seed,
                    "approach": approach,
                    **stats.summary(),
                    "bridge": robot.summary(),
                }
                write_json(options.out_dir / f"robot_episode{episode}.json", summary)
                summaries.append(summary)
                _print_episode(summary, console)
        # Back to rest along a checked path; on any other ending the bridge parks (robot.close) as before.
        run_summary["return"] = _approach(
            robot, table_rest_pose(robot.bus.table), "rest pose", safety, options.dry_run, console, settle=False
        )
    except BaseException as err:
        run_summary["stopped_by"] = "interrupted (Ctrl-C)" if isinstance(err, KeyboardInterrupt) else f"{type(err).__name__}: {err}"
        raise
    finally:
        robot.close(run_summary.get("stopped_by", "end of run"))
        run_summary["bridge"] = robot.summary()
        write_json(options.out_dir / "summary.json", run_summary)
        shutdown = run_summary["bridge"]["shutdown"] or {}
        how = "parked" if shutdown.get("parked") else "damped" if shutdown.get("damped") else "not enabled"
        console.print(f"robot {escape(options.robot)}: {how} and disabled ({escape(str(shutdown.get('reason', 'shutdown')))})")
    return summaries


def _write_trace(path: Path, approach: dict[str, np.ndarray], episode: dict[str, np.ndarray]) -> None:
    """Every target sent and the pose measured with it, (n, 14) in JOINT_NAMES order: the approach, then the policy."""
    arrays = {f"approach_{k}": v for k, v in approach.items()} | episode | {"joint_names": np.array(JOINT_NAMES)}
    atomic_write(path, lambda f: np.savez(f, **arrays))


def _print_episode(summary: dict, console: Console) -> None:
    bridge = summary["bridge"]
    infer = summary["latency_ms"].get("infer") or {}
    jitter = summary["control_period"]["jitter_ms"] or {}
    console.print(
        f"episode {summary['episode']} (seed {summary['seed']}): {summary['steps']} steps, {summary['chunks']} chunks, "
        f"{sum(summary['interventions'].values())} safety interventions, {sum(bridge['bridge_limited'].values())} bridge limits, "
        f"infer p50 {infer.get('p50', float('nan')):.1f} ms, jitter p99 {jitter.get('p99', float('nan')):.1f} ms"
    )
    if summary.get("stopped_by"):
        console.print(f"[yellow]episode {summary['episode']} ended early:[/] {escape(summary['stopped_by'])}")
