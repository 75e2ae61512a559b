"""`kinrt-edge eval [BUNDLE...] --task all --episodes N --seed S`: sim success rates shaped like the paper's table.

Every bundle runs the same (task, seed) episodes, each played as `run --sim` plays it (the same executor and
safety layer, without real-time pacing), in this process, a local process pool (``--jobs N``) or on Ray
(``--ray``, ``--ray-address``; sim/episode_pool.py). Per bundle: successes per task and
their average, the histogram of experts chosen per task, and, when a held-out
demonstration set and the clustering are given, the router's accuracy against the
kinematic archetype labels of those frames (the labels come from the saved scaler/PCA/
centroids, so they are the archetypes the router was trained to predict).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from kinrt_edge.core import tasks as task_names
from kinrt_edge.core.errors import ConfigError
from kinrt_edge.core.fsio import write_json
from kinrt_edge.data.archetypes import load_labels
from kinrt_edge.data.dataset_sources import open_dataset
from kinrt_edge.plugins import training_side
from kinrt_edge.runtime.bundle import load_bundle, resolve_bundle
from kinrt_edge.runtime.policy import Policy
from kinrt_edge.sim.episode_pool import EpisodeWorkers, episode_jobs, play_all
from kinrt_edge.sim.run import SimRunOptions, print_summary_table, report_episode, run_sim


def router_accuracy(bundle: Path, data_dir: Path, labels_path: Path, max_frames: int = 2000, seed: int = 0) -> dict:
    """Router choice vs archetype label on up to ``max_frames`` frames of a demonstration set."""
    policy = Policy.load(bundle)
    dataset = open_dataset(data_dir, image_size=policy.manifest.image_size)  # ours or a LeRobot dataset (frames resized)
    labels = load_labels(labels_path)
    model = labels.model
    if model is None:
        raise ValueError(f"{labels_path} holds task-id labels; router accuracy needs kinematic archetypes")
    rng = np.random.default_rng(seed)
    frames = np.sort(rng.choice(len(dataset), size=min(max_frames, len(dataset)), replace=False))
    chosen, truth, tasks = [], [], []
    for i in frames:
        frame = dataset.frame(int(i), horizon=labels.horizon)
        feed = policy.prefix_inputs(
            frame.images, task_names.recorded_prompt(frame.task, frame.prompt, policy.manifest.task_prompts), frame.state
        )
        chosen.append(int(policy.prefix.run(["expert"], feed)[0]))
        truth.append(int(model.predict(frame.action_chunk[None])[0]))
        tasks.append(frame.task)
    chosen, truth = np.array(chosen), np.array(truth)
    per_task = {t: float((chosen[np.array(tasks) == t] == truth[np.array(tasks) == t]).mean()) for t in sorted(set(tasks))}
    return {"frames": int(len(frames)), "accuracy": float((chosen == truth).mean()), "per_task": per_task}


class TorchSimPolicy:
    """The checkpoint's torch policy behind the runtime's interface, with the exported bundle's manifest
    (same names, rates, steps), so torch and the bundle run the very same episodes."""

    def __init__(self, checkpoint: Path, bundle: Path, threads: int | None):
        self.manifest = load_bundle(bundle)
        self.torch = training_side("`eval --torch`").torch_policy(checkpoint, steps=self.manifest.steps, threads=threads)

    @property
    def max_delay(self) -> int:
        return 0 if self.manifest.rtc is None else self.torch.max_delay

    def infer(self, images, prompt, state, seed=None, expert=None, committed=None):
        return self.torch.infer(images, prompt, state, seed=seed, expert=expert, committed=committed)


def evaluate(
    bundles: list[Path | None],
    options: SimRunOptions,
    console: Console,
    data_dir: Path | None = None,
    labels_path: Path | None = None,
    torch_checkpoint: Path | None = None,
    workers: EpisodeWorkers = EpisodeWorkers(),
) -> dict:
    """Evaluate each bundle (None: the embedded default) on ``workers``; with ``torch_checkpoint``, the torch policy runs
    instead, in this process, using the first bundle's manifest."""
    if torch_checkpoint:
        if workers != EpisodeWorkers():
            raise ConfigError("--torch plays its episodes in this process: leave out --jobs, --ray and --ray-address")
        played = _play_torch(resolve_bundle(bundles[0]), torch_checkpoint, options, console)
    else:
        played = _play_bundles(list(dict.fromkeys(map(resolve_bundle, bundles))), options, console, workers)
    results = {}
    for name, (bundle, summaries) in played.items():
        per_task: dict[str, dict] = {}
        for s in summaries:
            row = per_task.setdefault(s["task"], {"successes": 0, "episodes": 0, "experts": {}})
            row["successes"] += int(s["success"])
            row["episodes"] += 1
            for expert, count in s["experts"].items():
                row["experts"][expert] = row["experts"].get(expert, 0) + count
        rates = [r["successes"] / r["episodes"] for r in per_task.values()]
        entry = {
            "tasks": per_task,
            "average_success": float(np.mean(rates)) if rates else 0.0,
            "tasks_at_least_half": int(sum(r >= 0.5 for r in rates)),
        }
        if data_dir is not None and labels_path is not None:
            entry["router"] = router_accuracy(Path(bundle), data_dir, labels_path)
        results[name] = entry
    report = {
        "episodes_per_task": options.episodes,
        "seed": options.seed,
        "tasks": list(options.tasks),
        "chunk_execution": options.chunks.to_dict(),  # how chunks were executed: the same for every bundle
        "bundles": results,
    }
    _print(report, console)
    return report


def _play_torch(bundle: Path, checkpoint: Path, options: SimRunOptions, console: Console) -> dict[str, tuple[Path, list[dict]]]:
    name = f"torch:{Path(checkpoint).name}"
    console.print(f"[bold]evaluating[/] {escape(name)}")  # paths may hold [brackets]
    policy = TorchSimPolicy(checkpoint, bundle, options.threads)
    summaries = run_sim(bundle, replace(options, out_dir=options.out_dir / Path(name).name), console, policy=policy, label=f"eval {name}")
    return {name: (bundle, summaries)}


def _play_bundles(
    bundles: list[Path], options: SimRunOptions, console: Console, workers: EpisodeWorkers
) -> dict[str, tuple[Path, list[dict]]]:
    """Every bundle's episodes in one pool, each summary written and printed as it comes, then per bundle in
    (task, seed) order: its table and summary.json. Workers get one ONNX Runtime thread each unless told."""
    if (workers.count > 1 or workers.uses_ray) and options.threads is None:
        options = replace(options, threads=1)
    jobs = [job for bundle in bundles for job in episode_jobs(bundle, options, tag=str(bundle))]
    names = ", ".join(escape(str(b)) for b in bundles)  # paths may hold [brackets]
    console.print(f"[bold]evaluating[/] {names}: {len(jobs)} episodes in {escape(workers.describe())}")
    played: dict[str, list[dict]] = {str(b): [] for b in bundles}
    for job, summary in play_all(jobs, workers, console, "eval"):
        played[job.tag].append(report_episode(summary, options.out_dir / Path(job.tag).name, console))
    order = {task: i for i, task in enumerate(options.tasks)}
    for bundle in bundles:
        summaries = sorted(played[str(bundle)], key=lambda s: (order[s["task"]], s["seed"]))
        played[str(bundle)] = summaries
        console.print(f"[bold]{escape(str(bundle))}[/]")
        print_summary_table(summaries, console)
        write_json(options.out_dir / bundle.name / "summary.json", {"bundle": str(bundle), "episodes": summaries})
    return {str(b): (b, played[str(b)]) for b in bundles}


def _print(report: dict, console: Console) -> None:
    tasks = report["tasks"]
    table = Table(title=f"success # out of {report['episodes_per_task']} per task (seeds {report['seed']}..)")
    table.add_column("bundle")
    for t in tasks:
        table.add_column(t.replace("_", " "), justify="right")
    table.add_column("avg %", justify="right")
    table.add_column("router acc", justify="right")
    for name, entry in report["bundles"].items():
        cells = [str(entry["tasks"].get(t, {}).get("successes", "-")) for t in tasks]
        acc = entry.get("router", {}).get("accuracy")
        table.add_row(escape(Path(name).name), *cells, f"{100 * entry['average_success']:.1f}", "-" if acc is None else f"{100 * acc:.1f}%")
    console.print(table)
    experts = Table(title="experts chosen per task (chunks)")
    experts.add_column("bundle")
    experts.add_column("task")
    experts.add_column("histogram")
    for name, entry in report["bundles"].items():
        for t, row in entry["tasks"].items():
            experts.add_row(escape(Path(name).name), escape(t), "  ".join(f"e{k}:{v}" for k, v in sorted(row["experts"].items())))
    console.print(experts)


def save_report(path: Path, report: dict) -> None:
    write_json(path, report)
