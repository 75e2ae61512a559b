"""`python -m studies optimizations BUNDLE ...`: run the studies, print each result as it comes, optionally write the report."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import studies.optimizations as studies
from kinrt_edge.core.errors import ConfigError, KinRTError
from kinrt_edge.core.fsio import write_json
from studies.optimizations import OPT_IN, STUDIES, check_names, run_studies
from studies.optimizations.sharing import EXPERT_COUNTS, SHARING_VARIANTS, rss_probe


def print_result(name: str, result: dict) -> None:
    """A study's result as JSON on stdout; the fusions study's table on stderr too (stdout stays JSON)."""
    print(json.dumps({name: result}, indent=1, default=float), flush=True)
    if name == "fusions":
        from rich.console import Console

        from studies.optimizations.fusions_study import table

        Console(stderr=True, width=220).print(table(result))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m studies optimizations", description=studies.__doc__.splitlines()[0])
    parser.add_argument("bundle", type=Path)
    parser.add_argument("--checkpoint", type=Path, help="the bundle's checkpoint (the unrolled study needs it)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=10)
    parser.add_argument(
        "--only",
        default=",".join(STUDIES),
        help=f"comma-separated studies among {', '.join([*STUDIES, *OPT_IN])} (default: all but {', '.join(OPT_IN)})",
    )
    parser.add_argument("--json", type=Path, help="write the whole report here")
    # the sharing study's subprocess: one peak-RSS probe (see studies/optimizations/sharing.py)
    parser.add_argument("--rss", choices=SHARING_VARIANTS, help=argparse.SUPPRESS)
    parser.add_argument("--rss-graphs", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--rss-experts", choices=EXPERT_COUNTS, default="all", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.rss:
        print(json.dumps(rss_probe(args.bundle, args.rss, args.rss_experts, args.threads, args.rss_graphs)))
        return
    try:  # before the bundle loads: a typo fails at once
        names = check_names(s.strip() for s in args.only.split(",") if s.strip())
    except ConfigError as err:
        parser.error(str(err))
    if args.rounds < 1:
        parser.error(f"--rounds {args.rounds}: a study needs at least one timed round")
    try:
        report = run_studies(
            args.bundle,
            names,
            threads=args.threads,
            rounds=args.rounds,
            checkpoint=args.checkpoint,
            on_start=lambda name: print(f"--- {name}", file=sys.stderr, flush=True),
            on_result=print_result,
        )
    except KinRTError as err:  # a bad bundle or checkpoint: one line, as the kinrt-edge CLI prints it
        sys.exit(f"{parser.prog}: error: {err}")
    if args.json:
        write_json(args.json, report)


if __name__ == "__main__":
    sys.exit(main())
