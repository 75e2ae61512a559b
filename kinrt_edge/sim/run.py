"""``kinrt-edge run --sim``: the policy in closed loop on the simulated DIYRobot, episode after episode.

For each task and episode: reset the scene from the episode's seed, run the
chunk executor (cameras -> runtime -> safety -> servos) until the task's
success test holds or the step budget is spent, write the episode summary
JSON to ``out_dir`` and print a line. ``record`` adds one video of the whole
run, made off the control loop.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from rich.console import Console
from rich.markup import escape
from rich.table import Table

from kinrt_edge.core import tasks as task_names
from kinrt_edge.core.errors import ConfigError
from kinrt_edge.core.fsio import write_json
from kinrt_edge.core.text import shorten
from kinrt_edge.runtime.bundle import resolve_bundle
from kinrt_edge.runtime.chunk_execution import ChunkExecution
from kinrt_edge.runtime.executor import ChunkExecutor
from kinrt_edge.runtime.policy import Policy
from kinrt_edge.safety import SafetyLayer
from kinrt_edge.sim.env import DEFAULT_CONTROL_HZ, DIYRobotSim
from kinrt_edge.sim.progress import episode_bar
from kinrt_edge.sim.recorder import VideoRecorder


@dataclass(frozen=True)
class SimRunOptions:
    tasks: tuple[str, ...]
    episodes: int = 1
    seed: int = 0
    max_steps: int | None = None  # default: the task's budget
    control_hz: float | None = None  # default: the bundle's rate
    chunks: ChunkExecution = ChunkExecution()  # how chunks are executed, passed whole to the executor
    realtime: bool = True
    threads: int | None = None
    record: Path | None = None
    out_dir: Path = Path("runs")
    prompt: str | None = None  # sent for every task instead of the task's prompt


def task_prompts(manifest, options: SimRunOptions) -> dict[str, str]:
    """The prompt each task's episodes send: ``options.prompt`` when given, else the one the bundle was trained with
    for that task (its manifest's ``task_prompts``), else the DIYRobot's (`core.tasks.PROMPTS`). Checked to fit
    the policy before any episode starts, so a long prompt is one clear error, not a failure mid-run."""
    prompts = {t: options.prompt if options.prompt is not None else task_names.prompt_for(t, manifest.task_prompts) for t in options.tasks}
    for task, prompt in prompts.items():
        if not prompt.strip():
            raise ConfigError(f"the prompt is empty ({shorten(prompt)!r}); give the instruction as --prompt TEXT")
        needs = manifest.tokenizer.length(prompt, manifest.prompt_state_tokens)
        if needs > manifest.max_tokens:
            raise ConfigError(
                f"{task}: the prompt {shorten(prompt)!r} needs {needs} tokens with the template and state, the policy takes at most "
                f"{manifest.max_tokens}; give a shorter --prompt or use a bundle trained with this prompt"
            )
    return prompts


def run_sim(
    bundle: Path | None, options: SimRunOptions, console: Console | None = None, policy=None, label: str = "run --sim"
) -> list[dict]:
    """Run every (task, episode); return the episode summaries (also written as JSON).

    ``policy``: any object with the runtime's ``manifest`` and ``infer`` (e.g. the torch policy in
    evaluation) instead of loading ``bundle``.
    """
    console = console or Console(stderr=True)
    policy = policy or Policy.load(resolve_bundle(bundle), threads=options.threads)
    manifest = policy.manifest
    control_hz = float(options.control_hz or manifest.control_hz or DEFAULT_CONTROL_HZ)
    safety = SafetyLayer(control_hz)
    prompts = task_prompts(manifest, options)  # before the recorder opens its file
    recorder = VideoRecorder(options.record, tuple(manifest.camera_names), fps=control_hz) if options.record else None
    summaries = []
    video_error = None
    completed = False
    try:
        with episode_bar(console, len(options.tasks) * options.episodes, label) as advance:
            for task in options.tasks:
                with DIYRobotSim(
                    task, control_hz=control_hz, image_size=manifest.image_size, camera_names=tuple(manifest.camera_names)
                ) as sim:
                    summaries += _run_task(policy, sim, prompts[task], safety, options, control_hz, recorder, console, advance)
        completed = True
    finally:
        if recorder is not None:
            try:
                video = recorder.close()
                console.print(f"video: {escape(str(video))} ({recorder.frames} frames, {recorder.dropped} dropped)")
            except Exception as err:
                if not completed:  # the run's own error is the one to report
                    console.print(f"[yellow]warning:[/] the video was not written: {escape(str(err))}")
                video_error = err
    # a failed video must not cost the run's summary: write it, then report the video
    print_summary_table(summaries, console)
    write_json(options.out_dir / "summary.json", {"bundle": str(resolve_bundle(bundle)), "episodes": summaries})
    if video_error is not None:
        raise video_error
    return summaries


def _run_task(
    policy,
    sim: DIYRobotSim,
    prompt: str,
    safety: SafetyLayer,
    options: SimRunOptions,
    control_hz: float,
    recorder: VideoRecorder | None,
    console: Console,
    advance=lambda text: None,
) -> list[dict]:
    task = sim.task
    budget = episode_budget(task, options, control_hz)
    summaries = []
    console.print(f"{escape(task.name)}: prompt {escape(repr(prompt))}")  # the one sent, also in each episode summary
    with ChunkExecutor(
        policy,
        sim,
        safety,
        control_hz=control_hz,
        chunks=options.chunks,
        realtime=options.realtime,
    ) as executor:
        for episode in range(options.episodes):
            seed = options.seed + episode

            def on_step(step, target, seed=seed):  # the recorder copies the physics state: cheap
                recorder.submit(sim.model, sim.data, f"{task.name}  seed {seed}  step {step + 1}/{budget}")

            summary = play_episode(executor, sim, prompt, seed, budget, on_step=on_step if recorder is not None else None)
            summaries.append(report_episode(summary, options.out_dir, console))
            advance(f"{task.name} seed {seed} done")
    return summaries


def episode_budget(task, options: SimRunOptions, control_hz: float) -> int:
    """Control steps one episode may take: ``options.max_steps``, else the task's budget at this rate."""
    return options.max_steps or round(task.max_steps * control_hz / DEFAULT_CONTROL_HZ)


def play_episode(executor: ChunkExecutor, sim: DIYRobotSim, prompt: str, seed: int, budget: int, on_step=None) -> dict:
    """One episode from ``sim.reset(seed)`` -> its summary; what it plays depends on the task, seed and options alone
    (the episode pools run episodes one by one in any order and process and get the same outcomes)."""
    sim.reset(seed)
    stats = executor.run_episode(prompt, budget, stop_when=lambda: sim.succeeded, seed=seed, on_step=on_step)
    return {
        "task": sim.task.name,
        "prompt": prompt,  # the one the policy got
        "seed": seed,
        "success": bool(sim.succeeded),
        **stats.summary(),
        "sim_warnings": sim.warnings(),
    }


def report_episode(summary: dict, out_dir: Path, console: Console) -> dict:
    """Write an episode's summary as ``out_dir/TASK_seedS.json`` and print its line; returns it."""
    write_json(out_dir / f"{summary['task']}_seed{summary['seed']}.json", summary)
    latency = summary["latency_ms"].get("infer") or {}
    mark = "[green]success[/]" if summary["success"] else "[red]fail[/]"
    console.print(
        f"{escape(summary['task'])} seed {summary['seed']}: {mark} in {summary['steps']} steps, "
        f"{sum(summary['interventions'].values())} interventions, "
        f"{summary['rejected_chunks']} rejected chunks, infer p50 {latency.get('p50', float('nan')):.1f} ms"
    )
    return summary


def print_summary_table(summaries: list[dict], console: Console) -> None:
    table = Table(title="run --sim")
    for column in ("task", "success", "steps (mean)", "interventions", "infer p50 ms", "max boundary jump rad"):
        table.add_column(column)
    for name in dict.fromkeys(s["task"] for s in summaries):
        rows = [s for s in summaries if s["task"] == name]
        infer = [s["latency_ms"]["infer"]["p50"] for s in rows if s["latency_ms"].get("infer")]
        table.add_row(
            escape(name),
            f"{sum(s['success'] for s in rows)}/{len(rows)}",
            f"{sum(s['steps'] for s in rows) / len(rows):.0f}",
            str(sum(sum(s["interventions"].values()) for s in rows)),
            f"{sum(infer) / len(infer):.1f}" if infer else "-",
            f"{max(s['boundary_jump']['sent_max'] for s in rows):.3f}",
        )
    console.print(table)
