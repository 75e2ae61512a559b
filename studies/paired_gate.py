"""The closed-loop gate of a quantized bundle: sim success against its fp32 reference on the same seeds, paired.

    python -m studies paired_gate REFERENCE VARIANT --episodes 30 --seed 10000 --jobs 2 [--json gate.json] [--ray]

Both bundles run every task's held-out seeds in the unpaced sim (the same chunk execution, by default the CLI's; one ONNX Runtime
thread per worker); episode (task, seed) of one is paired with the same episode of the other. Paired binary
outcomes are compared with McNemar's exact test: only the discordant pairs count (b: the reference succeeds
and the variant fails; c: the other way), and under "no difference" each is a fair coin, so
p = P(Binomial(b + c, 1/2) at least as far from (b + c) / 2 as observed), two-sided. The variant passes when
p >= ALPHA over all episodes and p >= ALPHA / (number of tasks) on every task (Bonferroni: a loss concentrated on one
task is not averaged away by the others); the exit status is 1 when it does not. The figures go into RESULTS.md.
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
from pathlib import Path

from kinrt_edge.runtime.chunk_execution import ChunkExecution
from kinrt_edge.sim.episode_pool import EpisodeWorkers, episode_jobs, play_all
from kinrt_edge.sim.run import SimRunOptions, report_episode
from studies.episode_workers import add_worker_flags, workers_from

ALPHA = 0.05


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value for b and c discordant pairs."""
    n = b + c
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(min(b, c) + 1)) / 2**n
    return min(1.0, 2.0 * tail)


def pair(reference: list[dict], variant: list[dict]) -> dict:
    """Episode summaries of both bundles -> per task and overall: successes of each, discordant pairs, p-value.
    Every (task, seed) must be in both: an unpaired episode is an error, not dropped."""
    ref = {(s["task"], s["seed"]): bool(s["success"]) for s in reference}
    var = {(s["task"], s["seed"]): bool(s["success"]) for s in variant}
    if ref.keys() != var.keys():
        missing = sorted(ref.keys() ^ var.keys())[:5]
        raise ValueError(f"the two runs did not play the same episodes (e.g. {missing}); run both on the same tasks and seeds")

    def tally(keys) -> dict:
        keys = list(keys)
        b = sum(ref[k] and not var[k] for k in keys)
        c = sum(var[k] and not ref[k] for k in keys)
        return {
            "episodes": len(keys),
            "reference_successes": sum(ref[k] for k in keys),
            "variant_successes": sum(var[k] for k in keys),
            "reference_only": b,
            "variant_only": c,
            "p_value": mcnemar_exact(b, c),
        }

    tasks = sorted({t for t, _ in ref})
    per_task = {t: tally(k for k in ref if k[0] == t) for t in tasks}
    overall = tally(ref)
    task_alpha = ALPHA / max(len(tasks), 1)
    return {
        "tasks": per_task,
        "overall": overall,
        "alpha": ALPHA,
        "task_alpha": task_alpha,
        "within_noise": overall["p_value"] >= ALPHA and all(row["p_value"] >= task_alpha for row in per_task.values()),
    }


def run_gate(
    reference: Path,
    variant: Path,
    tasks: tuple[str, ...],
    episodes: int,
    seed: int,
    out_dir: Path,
    workers: EpisodeWorkers = EpisodeWorkers(count=2),
    max_steps: int | None = None,
    chunks: ChunkExecution = ChunkExecution(),
) -> dict:
    """Both bundles on the same episodes, every episode on ``workers`` (one ONNX Runtime thread each): the report.
    Each summary is written under ``out_dir``/reference|variant/TASK."""
    from rich.console import Console

    runs = {"reference": reference, "variant": variant}
    jobs = []
    for (name, path), task in itertools.product(runs.items(), tasks):
        options = SimRunOptions(
            tasks=(task,),
            episodes=episodes,
            seed=seed,
            max_steps=max_steps,
            chunks=chunks,
            realtime=False,
            threads=1,
            out_dir=out_dir / name / task,
        )
        jobs += episode_jobs(path, options, tag=name)
    summaries: dict[str, list[dict]] = {name: [] for name in runs}
    quiet = Console(quiet=True)
    for job, summary in play_all(jobs, workers, Console(stderr=True), "paired gate"):
        summaries[job.tag].append(report_episode(summary, job.options.out_dir, quiet))
    report = pair(summaries["reference"], summaries["variant"])
    return {
        "reference": str(reference),
        "variant": str(variant),
        "seed": seed,
        "episodes_per_task": episodes,
        "chunk_execution": chunks.to_dict(),  # the same for both bundles
        **report,
    }


def main(argv: list[str] | None = None) -> int:
    from rich.console import Console
    from rich.table import Table

    from kinrt_edge.core.fsio import write_json
    from kinrt_edge.core.tasks import resolve_tasks
    from kinrt_edge.runtime.bundle import load_bundle

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("reference", type=Path, help="the fp32 bundle")
    parser.add_argument("variant", type=Path, help="the bundle held to it (e.g. export --quantize's)")
    parser.add_argument("--task", default="all")
    parser.add_argument("--episodes", type=int, default=30, help="episodes per task (seeds seed, seed+1, ...)")
    parser.add_argument("--seed", type=int, default=10_000)
    add_worker_flags(parser)
    parser.add_argument("--max-steps", type=int, help="control ticks per episode (default: each task's budget)")
    parser.add_argument("--out", type=Path, default=Path("runs/paired_gate"))
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    workers = workers_from(args, parser)
    for path in (args.reference, args.variant):
        load_bundle(path)  # a broken bundle is one clear error before any episode runs
    tasks = resolve_tasks(args.task)
    report = run_gate(args.reference, args.variant, tasks, args.episodes, args.seed, args.out, workers, args.max_steps)
    table = Table(title=f"closed-loop gate: {args.variant} against {args.reference} ({args.episodes} paired episodes per task)")
    for column in ("task", "reference", "variant", "ref only", "variant only", "McNemar p"):
        table.add_column(column)
    for name, row in [*report["tasks"].items(), ("all", report["overall"])]:
        n = row["episodes"]
        table.add_row(
            name,
            f"{row['reference_successes']}/{n}",
            f"{row['variant_successes']}/{n}",
            str(row["reference_only"]),
            str(row["variant_only"]),
            f"{row['p_value']:.3f}",
        )
    console = Console()
    console.print(table)
    verdict = "within noise" if report["within_noise"] else "NOT within noise"
    console.print(f"{verdict} of the reference (McNemar exact: alpha {ALPHA} overall, {report['task_alpha']:.3g} per task)")
    if args.json:
        write_json(args.json, report)
    return 0 if report["within_noise"] else 1


if __name__ == "__main__":
    sys.exit(main())
