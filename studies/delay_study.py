"""Success against inference delay: how each way of switching chunks holds up as the policy gets slower.

    python -m studies delay_study --plain BUNDLE [--rtc BUNDLE] --episodes 20 --seed 10000 \\
        --delays 0,5,10,20 --chunks 10,25 --jobs 2 --json delay.json --plot delay.png [--data data/demos] [--ray]

Every cell runs the same held-out seeds in the unpaced sim, where the delay d (ticks between an
observation and the switch to the chunk computed from it) is imposed exactly, so a slow computer is
studied on a fast one and the figures do not depend on the machine. The methods:

  synchronous      the robot holds still for d ticks at each switch, then runs the new chunk from its start
  async            the next chunk is computed while the current one runs, joined d actions in (no commitment)
  async+inpaint    the same, the d committed actions inpainted into the chunk by the graph (--plain bundle)
  async+rtc        the same, with a model trained with training-time RTC (--rtc bundle)

Every other chunk-execution option is the CLI's default (kinrt_edge/runtime/chunk_execution.py); ``--crossfade K``
changes one: every method but synchronous blends each new chunk into the running one over K ticks after the switch
(``--crossfade 0`` reproduces the tables made before crossfading).

A cell needs S > d (S actions run per chunk) and S + d <= horizon. Per cell: success per task and on
average, the largest joint jump at a switch (sent, as asked of the safety layer, and in the policy's own
actions), the mean over episodes of each episode's p99 per-step acceleration (second difference of the
targets sent), and safety interventions per episode. ``--data``: the demonstrations' largest per-step joint
change, the reference for the jumps.
"""

from __future__ import annotations

import argparse
import itertools
from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from kinrt_edge.runtime.chunk_execution import ChunkExecution
from kinrt_edge.sim.episode_pool import EpisodeJob, EpisodeWorkers, episode_jobs, play_all
from kinrt_edge.sim.run import SimRunOptions, report_episode
from studies.episode_workers import add_worker_flags, workers_from

METHODS = ("synchronous", "async", "async+inpaint", "async+rtc")


@dataclass(frozen=True)
class Cell:
    method: str
    delay: int
    actions_per_chunk: int

    @property
    def name(self) -> str:
        return f"{self.method}_d{self.delay}_s{self.actions_per_chunk}"

    def chunks(self, base: ChunkExecution) -> ChunkExecution:
        """``base`` with this cell's delay, actions per chunk and method; a synchronous robot has stopped, so it has
        nothing to crossfade from (0 recorded, as the executor does it)."""
        synchronous = self.method == "synchronous"
        return replace(
            base,
            actions_per_chunk=self.actions_per_chunk,
            delay=self.delay,
            rtc=self.method in ("async+inpaint", "async+rtc"),
            synchronous=synchronous,
            crossfade=0 if synchronous else base.crossfade,
        )


def cells(methods, delays, chunks, horizon: int) -> list[Cell]:
    """Every (method, d, S) the executor can run: S > d and S + d <= horizon."""
    return [Cell(m, d, s) for m, s, d in itertools.product(methods, chunks, delays) if d < s and s + d <= horizon]


def cell_jobs(
    cell: Cell,
    bundle: Path,
    tasks: tuple[str, ...],
    episodes: int,
    seed: int,
    out_dir: Path,
    max_steps: int | None = None,
    base: ChunkExecution = ChunkExecution(),
) -> list[EpisodeJob]:
    """One cell's episodes, one ONNX Runtime thread each, tagged with the cell's name."""
    options = SimRunOptions(
        tasks=tasks,
        episodes=episodes,
        seed=seed,
        max_steps=max_steps,
        chunks=cell.chunks(base),
        realtime=False,
        threads=1,
        out_dir=out_dir / cell.name,
    )
    return episode_jobs(bundle, options, tag=cell.name)


def figures(summaries: list[dict]) -> dict:
    per_task: dict[str, list[bool]] = {}
    for s in summaries:
        per_task.setdefault(s["task"], []).append(bool(s["success"]))
    rates = {t: float(np.mean(v)) for t, v in per_task.items()}
    p99 = [s["acceleration"]["p99"] for s in summaries if s.get("acceleration")]
    return {
        "episodes": len(summaries),
        "success": rates,
        "average_success": float(np.mean(list(rates.values()))) if rates else 0.0,
        "max_jump_sent": max(s["boundary_jump"]["sent_max"] for s in summaries),
        "max_jump_requested": max(s["boundary_jump"]["requested_max"] for s in summaries),
        "max_jump_policy": max(s["boundary_jump"]["policy_max"] for s in summaries),
        "acceleration_p99": float(np.mean(p99)) if p99 else None,
        "interventions_per_episode": float(np.mean([sum(s["interventions"].values()) for s in summaries])),
        "committed_chunks": int(sum(s["committed_chunks"] for s in summaries)),
    }


def demonstration_step(data_dir: Path) -> float:
    """The largest per-step change of any joint in the demonstrations (rad, or m for the grippers)."""
    from kinrt_edge.data.dataset import DemoDataset

    episodes = DemoDataset(data_dir).iter_episodes(images=False)
    return float(max(np.abs(np.diff(episode.actions, axis=0)).max() for _, episode in episodes))


def plot(results: list[dict], path: Path) -> None:
    """Success against d, one line per method and S (S = 25 solid, 10 dashed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    for (method, s), rows in itertools.groupby(
        sorted(results, key=lambda r: (r["cell"]["method"], r["cell"]["actions_per_chunk"], r["cell"]["delay"])),
        key=lambda r: (r["cell"]["method"], r["cell"]["actions_per_chunk"]),
    ):
        rows = list(rows)
        d = [r["cell"]["delay"] for r in rows]
        ax.plot(d, [100 * r["average_success"] for r in rows], "-" if s >= 25 else "--", marker="o", label=f"{method}, S={s}")
    ax.set_xlabel("inference delay d (control ticks at 20 Hz)")
    ax.set_ylabel("average success (%)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--plain", type=Path, required=True, help="bundle of a model trained without RTC (its graphs inpaint)")
    parser.add_argument("--rtc", type=Path, help="bundle of a model trained with --rtc-max-delay (the async+rtc rows)")
    parser.add_argument("--task", default="all")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=10_000)
    parser.add_argument("--delays", default="0,5,10,20")
    parser.add_argument("--chunks", default="10,25")
    parser.add_argument("--methods", default=",".join(METHODS))
    add_worker_flags(parser)
    parser.add_argument("--out", type=Path, default=Path("runs/delay_study"))
    parser.add_argument("--json", type=Path)
    parser.add_argument("--plot", type=Path)
    parser.add_argument("--data", type=Path, help="demonstrations: their largest per-step change, beside the jumps")
    parser.add_argument("--max-steps", type=int, help="control ticks per episode (default: each task's budget)")
    parser.add_argument(
        "--crossfade", type=int, default=ChunkExecution().crossfade, help="blend each new chunk in over K ticks (not synchronous)"
    )
    return parser


def _methods(args, parser: argparse.ArgumentParser, plain) -> list[str]:
    """The methods asked for that the bundles can run (async+rtc needs --rtc; async+inpaint a bundle that inpaints)."""
    methods = [m for m in args.methods.split(",") if m != "async+rtc" or args.rtc is not None]
    unknown = sorted(set(methods) - set(METHODS))
    if unknown:
        parser.error(f"unknown methods {unknown}; choose from {', '.join(METHODS)}")
    if plain.rtc is None and "async+inpaint" in methods:  # it would run as async, silently: leave the rows out
        methods.remove("async+inpaint")
        print(f"{args.plain} was exported before real-time chunking: no async+inpaint rows (re-export it)")
    return methods


def _run_cells(todo: list[Cell], args, tasks: tuple[str, ...], base: ChunkExecution, console, workers: EpisodeWorkers) -> list[dict]:
    """Every cell's episodes on the workers (--jobs, --ray, --ray-address), a cell's line printed when its last episode
    is in; each episode's summary is written under ``--out``/CELL."""
    from rich.console import Console

    bundles = {c.name: args.rtc if c.method == "async+rtc" else args.plain for c in todo}
    jobs = [job for c in todo for job in cell_jobs(c, bundles[c.name], tasks, args.episodes, args.seed, args.out, args.max_steps, base)]
    left = Counter(job.tag for job in jobs)
    played: dict[str, list[dict]] = {c.name: [] for c in todo}
    results, quiet, by_name = {}, Console(quiet=True), {c.name: c for c in todo}
    for job, summary in play_all(jobs, workers, console, "delay study"):
        played[job.tag].append(report_episode(summary, job.options.out_dir, quiet))
        left[job.tag] -= 1
        if left[job.tag] == 0:
            cell = by_name[job.tag]
            r = {"cell": cell.__dict__, "bundle": str(bundles[cell.name]), "chunk_execution": job.options.chunks.to_dict()}
            in_order = sorted(played[cell.name], key=lambda s: (tasks.index(s["task"]), s["seed"]))  # not as they finished
            results[cell.name] = r = {**r, **figures(in_order)}
            console.print(f"{r['cell']} {100 * r['average_success']:.1f} % max jump {r['max_jump_sent']:.3f}")
    return [results[c.name] for c in todo]


def _print_table(report: dict, console) -> None:
    from rich.table import Table

    tasks = report["tasks"]
    table = Table(title=f"success against delay ({report['episodes_per_task']} episodes per task, seeds {report['seed']}..)")
    for column in ("method", "S", "d", "avg %", *tasks, "max jump", "accel p99", "interv/ep"):
        table.add_column(column.replace("_", " "))
    for r in report["cells"]:
        c = r["cell"]
        table.add_row(
            c["method"],
            str(c["actions_per_chunk"]),
            str(c["delay"]),
            f"{100 * r['average_success']:.1f}",
            *(f"{100 * r['success'].get(t, 0):.0f}" for t in tasks),
            f"{r['max_jump_sent']:.3f}",
            "-" if r["acceleration_p99"] is None else f"{r['acceleration_p99']:.4f}",
            f"{r['interventions_per_episode']:.1f}",
        )
    console.print(table)


def main(argv: list[str] | None = None) -> None:
    from rich.console import Console

    from kinrt_edge.core.errors import ConfigError
    from kinrt_edge.core.fsio import write_json
    from kinrt_edge.core.tasks import resolve_tasks
    from kinrt_edge.runtime.bundle import load_bundle

    parser = _parser()
    args = parser.parse_args(argv)
    workers = workers_from(args, parser)
    try:
        base = ChunkExecution(crossfade=args.crossfade)  # the CLI's defaults for the rest, refused before any cell runs
    except ConfigError as err:
        parser.error(str(err))
    plain = load_bundle(args.plain)
    methods = _methods(args, parser, plain)
    if args.rtc is not None and (load_bundle(args.rtc).rtc or {}).get("method") != "prefix_conditioning":
        parser.error(f"--rtc {args.rtc}: not a model trained with --rtc-max-delay (its manifest's rtc.method)")
    todo = cells(methods, [int(d) for d in args.delays.split(",")], [int(s) for s in args.chunks.split(",")], plain.horizon)
    tasks = resolve_tasks(args.task)
    console = Console()
    results = _run_cells(todo, args, tasks, base, console, workers)
    report = {
        "seed": args.seed,
        "episodes_per_task": args.episodes,
        "tasks": list(tasks),
        "chunk_execution": base.to_dict(),  # each cell's own, with its method, delay and S, is in the cell
        "cells": results,
    }
    if args.data is not None:
        report["demonstration_max_step"] = demonstration_step(args.data)
    _print_table(report, console)
    if args.json:
        write_json(args.json, report)
    if args.plot:
        plot(results, args.plot)


if __name__ == "__main__":
    main()
