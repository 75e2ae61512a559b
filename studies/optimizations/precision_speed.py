"""What each precision variant costs: `Policy.infer` end to end of the fp32 bundle and its variants, timed in turns.

    python -m studies precision_speed BUNDLE [--variants int8,int8-weights,...] [--threads 1] [--rounds 25] [--json out.json]

One process makes every variant (`studies.optimizations.precision.make_variant`: the exporter's quantizer with the gate off,
the study's patches for the variants it adds) into a temporary folder, loads them all beside the fp32 bundle and
times one seeded observation through each in turns (`studies.optimizations.timing.interleaved`, one warm-up call each), so
a busy machine slows them alike: read the ratios to fp32, not the milliseconds. The fidelity of the same variants is
`python -m studies precision`'s. Variants calibrated on frames (static) are left out: making them takes a
demonstration set.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from kinrt_edge.bench.observations import observation
from kinrt_edge.core.fsio import write_json
from kinrt_edge.runtime.policy import Policy
from studies.optimizations.precision import VARIANTS, make_variant, variant_names
from studies.optimizations.timing import interleaved

TIMED = [name for name, (_, kind, _) in VARIANTS.items() if kind not in ("MinMax", "Percentile")]
DEFAULT_VARIANTS = ("int8", "int8-weights", "int8-blocks", "int4-blocks")


def time_variants(bundle: Path, variants=DEFAULT_VARIANTS, threads: int = 1, rounds: int = 25, progress=lambda msg: None) -> dict:
    """{"ms": {name: summary, stages_p50}, "ratio_vs_fp32": {name: p50 / fp32's}} for fp32 and each variant."""
    with tempfile.TemporaryDirectory() as tmp:
        manifest = Policy.load(bundle).manifest
        paths = {"fp32": Path(bundle)}
        for name in variants:
            progress(f"{name}: quantizing")
            paths[name] = make_variant(bundle, name, Path(tmp) / name, manifest)
        calls, stages = {}, {}
        for name, path in paths.items():
            policy = Policy.load(path, threads=threads)
            o = observation(1, policy.manifest.camera_names, policy.state_stats)
            stages[name] = []
            calls[name] = lambda p=policy, o=o, s=stages[name]: s.append(p.infer(o.images, o.prompt, o.state, seed=0).timings_ms)
        progress(f"timing {len(calls)} bundles in turns, {rounds} rounds")
        report = interleaved(calls, rounds)
    for name, timings in stages.items():
        timings = timings[1:]  # the warm-up call
        report["ms"][name]["stages_p50"] = {k: float(np.median([t[k] for t in timings])) for k in timings[0]}
    return {"bundle": str(bundle), "threads": threads, "rounds": rounds, **report}


def table(report: dict) -> Table:
    t = Table(title=f"{report['bundle']}: Policy.infer end to end, {report['threads']} thread(s), {report['rounds']} rounds in turns")
    for column in ("variant", "p50 ms", "prefix p50", "denoise p50", "fp32 / variant"):
        t.add_column(column, justify="left" if column == "variant" else "right")
    for name, ms in report["ms"].items():
        stages = ms["stages_p50"]
        t.add_row(
            name, f"{ms['p50']:.2f}", f"{stages['prefix']:.2f}", f"{stages['denoise']:.2f}", f"{1 / report['ratio_vs_fp32'][name]:.2f}x"
        )
    return t


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m studies precision_speed", description=__doc__.splitlines()[0])
    parser.add_argument("bundle", type=Path)
    parser.add_argument("--variants", default=",".join(DEFAULT_VARIANTS), help=f"comma-separated, among {', '.join(TIMED)}")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--rounds", type=int, default=25)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    names = variant_names(parser, args.variants, TIMED)  # static variants are not timed here
    console = Console(stderr=True, width=200)
    with console.status("") as status:
        report = time_variants(args.bundle, names, args.threads, args.rounds, progress=status.update)
    console.print(table(report))
    if args.json:
        write_json(args.json, report)


if __name__ == "__main__":
    main()
