"""Sim episodes played in worker processes: this process, a local process pool, or Ray; results as they finish.

``play_all(jobs, workers, console, label)`` takes a list of :class:`EpisodeJob` (bundle, task, seed, options) and
yields ``(job, summary)`` for each episode as soon as it is done, advancing one progress bar. The callers (`eval`,
the delay study, the paired gate) group the summaries and write them; the workers only play. An episode's outcome
depends on its bundle, task, seed and options alone (`run.play_episode`), so the same jobs give the same successes
whichever worker plays them, in whatever order.

Where the episodes run (:class:`EpisodeWorkers`):

    count 1                  this process, one after another (nothing is spawned)
    count N                  N spawned processes (spawned, not forked: a child forked from a process that
                             already rendered with EGL hangs in its first render)
    ray                      a Ray started here with N CPUs, one episode per Ray task (`pip install 'kinrt-edge[ray]'`)
    ray_address ADDR         the Ray cluster at ADDR (host:port of its head, or "auto"); the cluster's CPUs decide
                             how many run at once. Every node needs kinrt-edge installed and the bundle at the same
                             path (a shared filesystem); summaries come back to this process, which writes them.

Ray is imported only for the last two. Each worker process keeps what it loaded (the policy's sessions, the
safety layer, one scene per task) for the next episode it gets.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, replace
from pathlib import Path

from rich.console import Console

from kinrt_edge.core.errors import ConfigError
from kinrt_edge.runtime.bundle import load_bundle
from kinrt_edge.runtime.executor import ChunkExecutor
from kinrt_edge.runtime.policy import Policy
from kinrt_edge.safety import SafetyLayer
from kinrt_edge.sim.env import DEFAULT_CONTROL_HZ, DIYRobotSim
from kinrt_edge.sim.progress import episode_bar
from kinrt_edge.sim.run import SimRunOptions, episode_budget, play_episode, task_prompts

RAY_INSTALL = "pip install 'kinrt-edge[ray]'"


@dataclass(frozen=True)
class EpisodeJob:
    bundle: Path  # a path every worker can read
    task: str
    seed: int
    options: SimRunOptions  # its max_steps, control_hz, chunks, threads and prompt; never paced in real time
    tag: str = ""  # the caller's name for the group the episode belongs to (a bundle, a study's cell)


@dataclass(frozen=True)
class EpisodeWorkers:
    count: int = 1  # worker processes; 1 without Ray: this process
    ray: bool = False  # start a local Ray with ``count`` CPUs
    ray_address: str | None = None  # join this Ray cluster instead

    @property
    def uses_ray(self) -> bool:
        return self.ray or self.ray_address is not None

    def describe(self) -> str:
        if self.ray_address is not None:
            return f"the Ray cluster at {self.ray_address}"
        if self.ray:
            return f"a local Ray with {self.count} workers"
        return "this process" if self.count == 1 else f"{self.count} worker processes"


def episode_jobs(bundle: Path, options: SimRunOptions, tag: str = "") -> list[EpisodeJob]:
    """Every (task, episode) of ``options``, task by task, seeds ``options.seed`` on."""
    unpaced = replace(options, realtime=False, record=None)
    return [EpisodeJob(Path(bundle), task, options.seed + i, unpaced, tag) for task in options.tasks for i in range(options.episodes)]


def play_all(jobs: list[EpisodeJob], workers: EpisodeWorkers, console: Console, label: str) -> Iterator[tuple[EpisodeJob, dict]]:
    """Each job's episode summary, as it finishes (in any order), with a progress bar over all of them. Every bundle's
    prompts are checked here first, so a prompt too long is one error before any worker starts."""
    check_workers(workers)
    for bundle in {job.bundle for job in jobs}:
        manifest = load_bundle(bundle)
        for options in {job.options for job in jobs if job.bundle == bundle}:
            task_prompts(manifest, replace(options, tasks=tuple(sorted({j.task for j in jobs if j.bundle == bundle}))))
    if workers.uses_ray:
        results = _on_ray(jobs, workers)
    elif workers.count == 1:
        results = _in_this_process(jobs)
    else:
        results = _on_process_pool(jobs, workers.count)
    with episode_bar(console, len(jobs), label) as advance:
        for job, summary in results:
            advance(f"{job.task} seed {job.seed} done")
            yield job, summary


# -- in the worker ---------------------------------------------------------------
_loaded: dict[tuple, object] = {}  # what a worker process loaded, kept for its next episodes


def play(job: EpisodeJob, loaded: dict | None = None) -> dict:
    """Play one episode (in whichever process runs it) -> its summary; ``loaded`` keeps the policy, safety layer
    and scenes for the next episode (default: this process's own)."""
    loaded = _loaded if loaded is None else loaded

    def _kept(key: tuple, make):
        if key not in loaded:
            loaded[key] = make()
        return loaded[key]

    options = job.options
    policy = _kept(("policy", job.bundle, options.threads), lambda: Policy.load(job.bundle, threads=options.threads))
    manifest = policy.manifest
    control_hz = float(options.control_hz or manifest.control_hz or DEFAULT_CONTROL_HZ)
    safety = _kept(("safety", control_hz), lambda: SafetyLayer(control_hz))
    cameras = tuple(manifest.camera_names)
    sim = _kept(
        ("sim", job.task, control_hz, manifest.image_size, cameras),
        lambda: DIYRobotSim(job.task, control_hz=control_hz, image_size=manifest.image_size, camera_names=cameras),
    )
    prompt = task_prompts(manifest, replace(options, tasks=(job.task,)))[job.task]
    with ChunkExecutor(policy, sim, safety, control_hz=control_hz, chunks=options.chunks, realtime=False) as executor:
        return play_episode(executor, sim, prompt, job.seed, episode_budget(sim.task, options, control_hz))


def _in_this_process(jobs: list[EpisodeJob]) -> Iterator[tuple[EpisodeJob, dict]]:
    loaded: dict[tuple, object] = {}
    try:
        for job in jobs:
            yield job, play(job, loaded)
    finally:
        for key, thing in loaded.items():
            if key[0] == "sim":
                thing.close()  # its renderer's GL context


# -- local process pool ----------------------------------------------------------
def _on_process_pool(jobs: list[EpisodeJob], count: int) -> Iterator[tuple[EpisodeJob, dict]]:
    import multiprocessing

    pool = ProcessPoolExecutor(max_workers=count, mp_context=multiprocessing.get_context("spawn"))
    try:
        pending = {pool.submit(play, job): job for job in jobs}
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                yield pending.pop(future), future.result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)  # an error: the episodes not started are dropped


# -- Ray ---------------------------------------------------------------------------
def check_workers(workers: EpisodeWorkers):
    """Ray imported (when asked for) and the cluster's head answering at ``ray_address``, else one ConfigError;
    -> the ray module, or None without Ray. Ray itself retries a head that is not there for minutes."""
    if not workers.uses_ray:
        return None
    try:
        import ray
    except ImportError:
        raise ConfigError(f"--ray and --ray-address need Ray, which is not installed: {RAY_INSTALL}") from None
    address = workers.ray_address
    if address not in (None, "auto"):
        host, _, port = address.rpartition(":")
        try:
            socket.create_connection((host or "127.0.0.1", int(port)), timeout=5).close()
        except (OSError, ValueError) as err:
            raise ConfigError(
                f"--ray-address {address}: no Ray cluster answers there ({err}); start its head with `ray start --head` "
                "and give its HOST:PORT, or use --ray for a local one"
            ) from None
    return ray


def _connect(ray, workers: EpisodeWorkers) -> None:
    if workers.ray_address is None:
        # the workers print nothing of ours; Ray's own forwarded lines (its metrics agent's, in 2.53) would bury the episodes'
        ray.init(address="local", num_cpus=workers.count, include_dashboard=False, logging_level="warning", log_to_driver=False)
        return
    try:
        ray.init(address=workers.ray_address, logging_level="warning")
    except (ConnectionError, RuntimeError, ValueError) as err:
        raise ConfigError(f"--ray-address {workers.ray_address}: could not join the Ray cluster ({str(err).splitlines()[0]})") from None


def _on_ray(jobs: list[EpisodeJob], workers: EpisodeWorkers) -> Iterator[tuple[EpisodeJob, dict]]:
    ray = check_workers(workers)
    os.environ.setdefault("RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO", "0")  # no GPUs asked for: leave the devices alone, no warning
    _connect(ray, workers)
    remote_play = ray.remote(num_cpus=1)(play)
    pending = {}
    try:
        pending = {remote_play.remote(job): job for job in jobs}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                job = pending.pop(ref)
                try:
                    summary = ray.get(ref)
                except ray.exceptions.RayTaskError as err:  # the worker's own error, not Ray's wrapper of it
                    raise (err.cause if isinstance(err.cause, Exception) else err) from None
                yield job, summary
    finally:
        for ref in pending:
            ray.cancel(ref)
        ray.shutdown()
