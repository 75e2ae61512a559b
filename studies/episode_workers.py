"""The sim studies' flags for where their episodes run (kinrt_edge/sim/episode_pool.py): --jobs, --ray, --ray-address."""

from __future__ import annotations

import argparse

from kinrt_edge.core.errors import ConfigError
from kinrt_edge.sim.episode_pool import EpisodeWorkers, check_workers


def add_worker_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--jobs", type=int, default=2, help="episodes played at once: worker processes (or local Ray workers), one thread each"
    )
    parser.add_argument("--ray", action="store_true", help="play the episodes as Ray tasks on a local Ray (pip install 'kinrt-edge[ray]')")
    parser.add_argument(
        "--ray-address", help="play them on the Ray cluster at HOST:PORT (or auto); the bundles must be at the same paths on every node"
    )


def workers_from(args: argparse.Namespace, parser: argparse.ArgumentParser) -> EpisodeWorkers:
    """The workers the flags ask for, Ray and the cluster checked now: a usage error, not a traceback later."""
    if args.jobs < 1:
        parser.error(f"--jobs {args.jobs}: give 1 or more")
    workers = EpisodeWorkers(count=args.jobs, ray=args.ray, ray_address=args.ray_address)
    try:
        check_workers(workers)
    except ConfigError as err:
        parser.error(str(err))
    return workers
