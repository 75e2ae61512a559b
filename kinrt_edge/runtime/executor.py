"""The chunk executor: observation -> policy -> safety -> one target per control tick. Shared by
``kinrt-edge run --sim`` and ``run --robot``.

How chunks are executed is one options object, :class:`ChunkExecution` (kinrt_edge/runtime/chunk_execution.py).
Timing, with S = ``actions_per_chunk`` and d = ``delay``::

    tick:        ... S-d ........ S | 0 ... S-d ........ S | 0 ...
    current chunk   observe ->  switch  (new chunk from its index d)
                    \\__ the next chunk is computed here, in a background thread __/

The next chunk **is computed while the current one executes**: d ticks
before the current chunk's S-th action, the executor reads the robot's state
and cameras and hands them to a worker thread, which runs the policy and the
safety check. The new chunk's first d actions belong to ticks that have gone
by when it arrives, so execution resumes from its index d (latency
compensation: no jump back in time at the boundary). The safety check runs
against the command that will really precede the new chunk (the current
chunk's action S-1 and the speed into it), so the boundary is checked for
position, velocity and acceleration like any other step.

**Real-time chunking** (``rtc``, for bundles whose graphs take it): the d
actions that run between the observation and the switch are committed, so
the executor hands them to the policy, which makes them the new chunk's
first d actions and continues them (in-graph inpainting, or the model's own
prefix conditioning): the chunk it switches to starts where the robot is
going, not where an unconditioned sample happens to start. d is the
inference delay in ticks: fixed (``delay``, what the sim imposes), or on
the robot the p95 of the measured latency plus a tick (``adaptive_delay``),
capped by the model's maximum delay. ``synchronous``: the robot instead holds
still at the switch until the next chunk is there (d ticks in the sim) and
runs it from its first action.

**Crossfade** (``crossfade`` K > 0, at most S): the new chunk's first K
actions after the switch are blended with the current chunk's actions for the
same ticks, the new one's weight rising linearly (1/(K+1) ... K/(K+1)), so a
chunk that disagrees with the one before it takes over over K ticks instead of
at once (a short form of ACT's temporal ensembling). It applies after any
commitment, before the safety check, and never when synchronous (the robot
has stopped, so there is no running plan to blend from).

If the policy is late (``realtime``, inference longer than d ticks), the
robot goes on with the current chunk's remaining actions (H > S + d leaves
some); the new chunk is then re-checked from the actual last command and
joined at the matching index. If the current chunk runs out, the last target
is held (``starved_steps``). Without ``realtime`` (the simulator running as
fast as it can), the executor waits for the worker at the switch instead, so
results do not depend on the machine's speed; with ``delay=0`` that is
plain synchronous execution.

A robot is anything with the :class:`Robot` methods (the simulator, the CAN
bridge). Every target the executor sends has been through the safety layer.
"""

from __future__ import annotations

import sys
import time
from collections import Counter
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from kinrt_edge.core.errors import ObservationError, RobotMismatchError
from kinrt_edge.runtime.chunk_execution import ChunkExecution


class Robot(Protocol):
    """What the executor drives. Units: rad for arm joints, m of finger travel for grippers."""

    joint_names: tuple[str, ...]  # must equal the policy's, in order
    camera_names: tuple[str, ...]  # cameras this robot has (optional: else checked at the first frame)

    def read_state(self) -> np.ndarray:
        """Measured joint positions (14,), in ``joint_names`` order."""

    def read_images(self) -> dict[str, np.ndarray]:
        """Latest frame of each camera: name -> uint8 (S, S, 3) at the policy's image size."""

    def send_targets(self, targets: np.ndarray) -> None:
        """Command absolute joint targets (14,) for the coming control period; must not block for long."""


class SafetyResult(Protocol):
    targets: np.ndarray  # (n, D) safe to send, in order
    rejected: bool  # nothing safe was found: the chunk holds the current pose
    elapsed_ms: float
    interventions: list  # what the layer changed; a rejection's last one says why (``.detail``)

    def counts(self) -> dict[str, int]:
        """Interventions by reason."""


class Safety(Protocol):
    """The safety layer (kinrt_edge.safety.SafetyLayer): every target passes through `check` before it is sent."""

    dt: float  # the control period it checks steps of

    def check(self, chunk: np.ndarray, start: np.ndarray, start_velocity: np.ndarray) -> SafetyResult: ...


class PolicyLike(Protocol):
    manifest: Any  # .joint_names .camera_names .horizon .action_dim .control_hz .image_size
    max_delay: int  # committed actions infer() takes (real-time chunking); 0 or absent: none

    def infer(self, images: dict[str, np.ndarray], prompt: str, state: np.ndarray, seed: int | None = None, **committed) -> Any:
        """-> object with .actions (H, D) absolute targets, .expert, .router_probs, .timings_ms; ``committed=`` (d, D)
        absolute targets the robot runs before the chunk takes over, when max_delay >= d > 0"""

    # optional: ``failure() -> Exception | None``, checked every tick (a remote policy's dropped link stops the robot at once)


def check_policy_fits(manifest, robot: Robot, control_hz: float, chunks: ChunkExecution) -> None:
    """Refuse a bundle that does not fit the robot or the loop, naming what differs and what to do."""
    names, robot_names = tuple(manifest.joint_names), tuple(robot.joint_names)
    if names != robot_names:
        if len(names) != len(robot_names):
            what = f"{len(names)} joints, the robot has {len(robot_names)}"
        elif set(names) == set(robot_names):
            what = "the same joints in a different order"
        else:
            what = f"joints {sorted(set(names) - set(robot_names))} the robot does not have"
        raise RobotMismatchError(
            f"the bundle's policy drives {what} (bundle: {list(names)}, robot: "
            f"{list(robot_names)}); export it for this robot's joint order (kinrt_edge/core/joints.py)"
        )
    # (the model's own action_dim may be larger than the robot's joints: openpi pads to 32; the runtime drops it)
    if abs(float(manifest.control_hz) - control_hz) > 1e-6:
        raise RobotMismatchError(
            f"the policy was trained for {manifest.control_hz:g} Hz control but the loop "
            f"runs at {control_hz:g} Hz; use --control-hz {manifest.control_hz:g}"
        )
    actions, delay = chunks.actions_per_chunk, chunks.delay  # delay < actions: ChunkExecution's own check
    if actions + delay > manifest.horizon:
        raise RobotMismatchError(
            f"{actions} actions per chunk with a delay of {delay} ticks do not fit "
            f"the policy's horizon of {manifest.horizon}: need actions + delay <= horizon "
            f"(--actions-per-chunk between {delay + 1} and {manifest.horizon - delay})"
        )
    cameras = getattr(robot, "camera_names", None)  # a robot that cannot list them is checked at its first frame
    missing = [c for c in manifest.camera_names if cameras is not None and c not in cameras]
    if missing:
        raise RobotMismatchError(f"the policy needs cameras {missing} the robot does not have (robot cameras: {list(robot.camera_names)})")


def percentiles(values, qs=(50, 95)) -> dict[str, float] | None:
    if len(values) == 0:
        return None
    return {f"p{q}": float(np.percentile(values, q)) for q in qs}


@dataclass
class EpisodeStats:
    """What one episode did; :meth:`summary` is the JSON-ready view."""

    control_hz: float
    realtime: bool
    execution: ChunkExecution  # how the chunks were executed, recorded whole in the summary
    steps: int = 0
    chunks: int = 0
    rejected_chunks: int = 0
    rejected_in_row: int = 0  # consecutive rejected chunks, up to the last one started
    stopped_by: str | None = None  # why the episode ended before max_steps (None: it ran them, or stop_when said so)
    late_switches: int = 0  # chunk switches that waited past their tick
    late_steps: int = 0  # ticks run on the previous chunk's tail while the policy was late
    starved_steps: int = 0  # ticks that held the last target: no action left at all
    waited_steps: int = 0  # synchronous: ticks held still at a switch while the next chunk was computed
    committed_chunks: int = 0  # chunks computed with the actions committed before their switch (real-time chunking)
    delays: list[int] = field(default_factory=list)  # the inference delay (ticks) each chunk after the first was planned with
    masked_camera_frames: int = 0  # camera frames missing (stale or stalled) and masked out of an observation
    interventions: Counter = field(default_factory=Counter)
    experts: Counter = field(default_factory=Counter)
    stage_ms: dict[str, list[float]] = field(default_factory=dict)
    send_times: list[float] = field(default_factory=list)
    accelerations: list[float] = field(default_factory=list)  # per tick: the largest |second difference| of the targets sent
    boundary_policy: tuple[float, str] = (0.0, "")  # largest jump at a chunk boundary in the policy's own actions, joint
    boundary_raw: tuple[float, str] = (0.0, "")  # the same in what the executor asked the safety layer for (after any crossfade)
    boundary_sent: tuple[float, str] = (0.0, "")  # the same after the safety layer

    def add_timing(self, stage: str, ms: float) -> None:
        self.stage_ms.setdefault(stage, []).append(float(ms))

    def jitter_ms(self) -> np.ndarray:
        periods = np.diff(self.send_times) * 1e3
        return np.abs(periods - 1e3 / self.control_hz)

    def summary(self) -> dict:
        jitter = self.jitter_ms()
        return {
            "chunk_execution": self.execution.to_dict(),
            "steps": self.steps,
            "chunks": self.chunks,
            "rejected_chunks": self.rejected_chunks,
            "stopped_by": self.stopped_by,
            "late_switches": self.late_switches,
            "late_steps": self.late_steps,
            "starved_steps": self.starved_steps,
            "waited_steps": self.waited_steps,
            "committed_chunks": self.committed_chunks,
            "delay": percentiles(self.delays, (50, 95)),  # as planned per chunk (ticks); the options' delay is the start
            "acceleration": None
            if not self.accelerations
            else {"p99": float(np.percentile(self.accelerations, 99)), "max": float(max(self.accelerations))},
            "masked_camera_frames": self.masked_camera_frames,
            "interventions": dict(sorted(self.interventions.items())),
            "experts": {str(k): v for k, v in sorted(self.experts.items())},
            "latency_ms": {stage: percentiles(v) for stage, v in self.stage_ms.items()},
            "boundary_jump": {
                "requested_max": self.boundary_raw[0],
                "requested_joint": self.boundary_raw[1],
                "policy_max": self.boundary_policy[0],
                "policy_joint": self.boundary_policy[1],
                "sent_max": self.boundary_sent[0],
                "sent_joint": self.boundary_sent[1],
            },
            "control_period": {
                "nominal_ms": 1e3 / self.control_hz,
                "paced": self.realtime,  # without pacing the periods measure compute speed, not jitter
                "jitter_ms": percentiles(jitter, (50, 99)) if self.realtime else None,
                "max_jitter_ms": float(jitter.max()) if self.realtime and len(jitter) else None,
            },
        }


@dataclass
class _Plan:
    """A chunk in flight or in use: the actions asked for and the safe ones from ``offset`` on."""

    raw: np.ndarray  # (H, 14) what the safety layer was asked for: the policy's actions, crossfaded if asked
    offset: int  # raw index of safe[0]
    safe: SafetyResult
    expert: int
    timings_ms: dict[str, float]  # policy stages + "infer" (wall) + "safety"
    policy_raw: np.ndarray  # (H, 14) as the policy returned it


def crossfade(actions: np.ndarray, start: int, running: np.ndarray) -> np.ndarray:
    """``actions`` with rows start .. start+K-1 blended with ``running`` (K, D), the plan they replace for the same
    ticks: the new actions' weight rises 1/(K+1) ... K/(K+1), so the switch spreads over K ticks."""
    k = min(len(running), len(actions) - start)
    weight = (np.arange(1, k + 1, dtype=np.float64) / (len(running) + 1))[:, None]
    out = actions.copy()
    out[start : start + k] = (1.0 - weight) * running[:k] + weight * actions[start : start + k]
    return out


class ChunkExecutor:
    """Runs episodes of one policy on one robot; checks at construction that the two fit.

    ``chunks``: how chunks are executed (:class:`ChunkExecution`: actions per
    chunk, delay, real-time chunking, synchronous, crossfade, adaptive delay;
    see the module docstring). ``realtime``: pace ticks with the wall clock
    (always, on hardware). While it runs, Python's thread switch interval is
    lowered to 1 ms so the control thread wakes on time while the worker runs
    Python code (the safety layer).
    """

    LATENCY_WINDOW = 20  # chunks whose latency the adaptive delay looks at

    def __init__(
        self,
        policy: PolicyLike,
        robot: Robot,
        safety: Safety,
        *,
        control_hz: float,
        chunks: ChunkExecution = ChunkExecution(),
        realtime: bool = True,
        max_rejected_chunks: int | None = 3,
    ):
        check_policy_fits(policy.manifest, robot, control_hz, chunks)
        if abs(safety.dt * control_hz - 1.0) > 1e-9:
            raise RobotMismatchError(
                f"the safety layer checks steps of {safety.dt:g} s but the loop runs at "
                f"{control_hz:g} Hz; build SafetyLayer(control_hz={control_hz:g})"
            )
        self.policy, self.robot, self.safety = policy, robot, safety
        self.control_hz = float(control_hz)
        self.dt = 1.0 / self.control_hz
        self.chunks, self.realtime = chunks, realtime
        # what the options leave to the policy and the pacing, resolved once; ``delay`` then follows the latency
        self.delay = chunks.delay
        rtc = chunks.rtc
        if rtc is None:  # on for a model trained with prefix conditioning; inpainting is asked for (--rtc)
            rtc = (getattr(policy.manifest, "rtc", None) or {}).get("method") == "prefix_conditioning"
        self.max_delay = int(getattr(policy, "max_delay", 0)) if rtc else 0  # 0: nothing committed
        self.crossfade = 0 if chunks.synchronous else min(chunks.crossfade, chunks.actions_per_chunk)  # done by the next switch
        adaptive = chunks.adaptive_delay
        self.adaptive_delay = realtime and not chunks.synchronous if adaptive is None else adaptive
        if max_rejected_chunks is not None and not (isinstance(max_rejected_chunks, int) and max_rejected_chunks >= 1):
            raise ValueError(f"max_rejected_chunks must be a whole number >= 1 (None: never stop), got {max_rejected_chunks!r}")
        self.max_rejected_chunks = max_rejected_chunks
        self._latencies_ms: list[float] = []
        self._cameras = tuple(policy.manifest.camera_names)
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="kinrt-policy")
        self._switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(0.001)

    # ------------------------------------------------------------------ worker side
    def _plan(self, images, state, prompt: str, seed: int | None, skip: int, start, start_velocity, committed=None, running=None) -> _Plan:
        """Policy then safety, for a chunk that will follow the command ``start`` (runs in the worker); ``running``:
        the current chunk's targets for the ticks after the switch, crossfaded into the new chunk's first ones."""
        t0 = time.perf_counter()
        extra = {} if committed is None else {"committed": committed}
        out = self.policy.infer(images, prompt, state, seed=seed, **extra)
        timings = {stage: float(ms) for stage, ms in out.timings_ms.items()}
        timings["infer"] = (time.perf_counter() - t0) * 1e3
        policy_raw = np.asarray(out.actions, dtype=np.float64)
        raw = policy_raw if running is None else crossfade(policy_raw, skip, running)
        safe = self.safety.check(raw[skip:], start, start_velocity)
        timings["safety"] = safe.elapsed_ms
        return _Plan(raw, skip, safe, int(out.expert), timings, policy_raw)

    # ------------------------------------------------------------------ control side
    def _observe(self, stats: EpisodeStats):
        t0 = time.perf_counter()
        state = self.robot.read_state()
        images = self.robot.read_images()
        stats.add_timing("observe", (time.perf_counter() - t0) * 1e3)
        frames = {c: images[c] for c in self._cameras if c in images}
        if not frames:
            raise ObservationError(
                f"no camera gave a fresh frame (the policy needs {list(self._cameras)}); check the cameras and their max age"
            )
        # A stale or stalled camera is left out and masked by the policy rather than stalling the loop.
        stats.masked_camera_frames += len(self._cameras) - len(frames)
        return frames, state

    def _next_delay(self, plan: _Plan) -> None:
        """The delay the next chunk is planned with: the p95 of the measured latency (policy + safety) plus a tick,
        in ticks, at most what the model takes committed and what the chunk leaves (s > d, s + d <= H)."""
        if not self.adaptive_delay:
            return
        self._latencies_ms = [*self._latencies_ms, plan.timings_ms["infer"] + plan.timings_ms["safety"]][-self.LATENCY_WINDOW :]
        ticks = int(np.ceil(np.percentile(self._latencies_ms, 95) / (1e3 * self.dt))) + 1
        cap = min(self.chunks.actions_per_chunk - 1, self.policy.manifest.horizon - self.chunks.actions_per_chunk)
        if self.max_delay:
            cap = min(cap, self.max_delay)
        self.delay = max(1, min(ticks, cap))

    def run_episode(
        self,
        prompt: str,
        max_steps: int,
        *,
        stop_when: Callable[[], bool] | None = None,
        seed: int | None = None,
        on_step: Callable[[int, np.ndarray], None] | None = None,
    ) -> EpisodeStats:
        """Drive the robot for up to ``max_steps`` control ticks, or until ``stop_when()`` after a tick.

        ``seed`` makes the policy's sampling noise reproducible (chunk k uses a seed derived from it);
        ``on_step(tick, target)`` is called after each command (keep it cheap: it runs in the loop).
        """
        stats = EpisodeStats(self.control_hz, self.realtime, self.chunks)
        chunk_seed = (lambda k: None) if seed is None else (lambda k: seed * 100_003 + k)
        images, state = self._observe(stats)
        last_sent, last_step = state.copy(), np.zeros_like(state)  # at rest at the measured pose
        plan = self._plan(images, state, prompt, chunk_seed(0), 0, last_sent, last_step / self.dt)
        self._start_chunk(plan, last_sent, stats)
        if self._stop_for_rejections(plan, stats):
            return stats
        index = 0  # next safe target of ``plan`` to send
        switch_at = min(self.chunks.actions_per_chunk, len(plan.safe.targets))  # where the next chunk takes over
        pending: tuple[Future, int, int] | None = None  # (worker result, tick observed, offset it was checked at)
        clock = time.perf_counter()
        for tick in range(max_steps):
            self._raise_if_failed(pending)
            if pending is not None and index >= switch_at:
                future, observed, checked_at = pending
                if self._ready(future, tick - observed - 1):
                    pending = None
                    # raw[0] was meant for the tick right after the observation; a synchronous robot held still since
                    offset = 0 if self.chunks.synchronous else tick - observed - 1
                    new = future.result()
                    if offset != checked_at:  # joined later than planned: check from what was really sent
                        stats.late_switches += 1
                        new = self._rejoin(new, offset, last_sent, last_step)
                    if new is not None:
                        plan, index = new, 0
                        self._start_chunk(plan, last_sent, stats)
                        if self._stop_for_rejections(plan, stats):
                            break  # the rejected chunk holds the pose; the owner parks the robot
                        switch_at = min(self.chunks.actions_per_chunk, len(plan.safe.targets))
                elif self.chunks.synchronous:
                    stats.waited_steps += 1
                else:
                    stats.late_steps += 1
            if pending is not None and self.chunks.synchronous and index >= switch_at:
                target = last_sent  # the robot waits for its next chunk
            elif index < len(plan.safe.targets):
                target = plan.safe.targets[index]
                index += 1
            else:
                target = last_sent  # nothing left to follow: hold
                stats.starved_steps += 1
            self.robot.send_targets(target)
            stats.send_times.append(time.perf_counter())
            stats.accelerations.append(float(np.abs(target - last_sent - last_step).max()) if stats.steps else 0.0)
            last_step, last_sent = target - last_sent, target.copy()
            stats.steps += 1
            if on_step is not None:
                on_step(tick, target)
            if stop_when is not None and stop_when():
                break
            if pending is None and index >= switch_at - (0 if self.chunks.synchronous else self.delay):
                pending = self._submit_next(plan, index, switch_at, prompt, chunk_seed(stats.chunks), last_sent, last_step, tick, stats)
            if self.realtime:
                delay = clock + (tick + 1) * self.dt - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
        if pending is not None:
            pending[0].result()  # let the worker finish before the next episode resets the robot
        return stats

    def _stop_for_rejections(self, plan: _Plan, stats: EpisodeStats) -> bool:
        """After ``max_rejected_chunks`` rejected chunks in a row, end the episode with the safety layer's reason
        rather than hold still for ever."""
        if self.max_rejected_chunks is None or stats.rejected_in_row < self.max_rejected_chunks:
            return False
        why = plan.safe.interventions[-1].detail if plan.safe.interventions else "no reason given"
        stats.stopped_by = f"{stats.rejected_in_row} chunks in a row rejected by the safety layer; the last: {why}"
        return True

    def _raise_if_failed(self, pending) -> None:
        """Stop at this tick, before another target is sent, when the next chunk cannot come: its inference failed, or
        the policy reports itself unusable (``failure()``: a remote policy whose link dropped). The robot is then
        parked by its owner instead of running out the current chunk."""
        if pending is not None and pending[0].done() and pending[0].exception() is not None:
            raise pending[0].exception()
        failure = getattr(self.policy, "failure", None)
        error = failure() if failure is not None else None
        if error is not None:
            raise error

    def _ready(self, future: Future, elapsed: int) -> bool:
        """Whether the next chunk takes over now: in real time when it is there; in the unpaced sim after the
        imposed delay (synchronous: the robot holds still that long), waiting for the worker if need be."""
        if self.realtime:
            return future.done()
        return not self.chunks.synchronous or elapsed >= self.delay

    def _submit_next(self, plan, index, switch_at, prompt, seed, last_sent, last_step, tick, stats) -> tuple[Future, int, int]:
        """Observe and hand the next chunk to the worker, to follow what will precede it: target switch_at-1 and the
        speed into it; with real-time chunking, the targets until then are committed to the policy."""
        images, state = self._observe(stats)
        ahead = switch_at - index  # ticks still to run on this chunk before the switch
        committed = running = None
        if ahead > 0:
            targets = plan.safe.targets
            boundary = targets[switch_at - 1]
            speed = (boundary - (targets[switch_at - 2] if switch_at >= 2 else last_sent)) / self.dt
            if self.max_delay:
                committed = targets[index : index + min(ahead, self.max_delay)]
                stats.committed_chunks += 1
        else:
            ahead, boundary, speed = 0, last_sent, (0.0 if self.chunks.synchronous else 1.0) * last_step / self.dt
        after = max(index, switch_at)  # the current chunk's target for the new chunk's first tick
        if self.crossfade and after < len(plan.safe.targets):
            running = plan.safe.targets[after : after + self.crossfade]
        stats.delays.append(ahead)
        future = self._pool.submit(self._plan, images, state, prompt, seed, ahead, boundary, speed, committed, running)
        return future, tick, ahead

    def _rejoin(self, plan: _Plan, offset: int, last_sent: np.ndarray, last_step: np.ndarray) -> _Plan | None:
        """The plan from raw index ``offset``, safety-checked from the actual last command; None if all past."""
        if offset >= len(plan.raw):
            return None
        safe = self.safety.check(plan.raw[offset:], last_sent, last_step / self.dt)
        timings = dict(plan.timings_ms, safety=plan.timings_ms["safety"] + safe.elapsed_ms)
        return _Plan(plan.raw, offset, safe, plan.expert, timings, plan.policy_raw)

    def _start_chunk(self, plan: _Plan, last_sent: np.ndarray, stats: EpisodeStats) -> None:
        self._next_delay(plan)
        stats.chunks += 1
        stats.experts[plan.expert] += 1
        for stage, ms in plan.timings_ms.items():
            stats.add_timing(stage, ms)
        stats.rejected_chunks += int(plan.safe.rejected)
        stats.rejected_in_row = stats.rejected_in_row + 1 if plan.safe.rejected else 0
        stats.interventions.update(plan.safe.counts())
        policy = np.abs(plan.policy_raw[plan.offset] - last_sent)
        requested = np.abs(plan.raw[plan.offset] - last_sent)
        sent = np.abs(plan.safe.targets[0] - last_sent)
        names = self.robot.joint_names
        if np.isfinite(policy).all() and policy.max() > stats.boundary_policy[0]:
            stats.boundary_policy = (float(policy.max()), names[int(policy.argmax())])
        if np.isfinite(requested).all() and requested.max() > stats.boundary_raw[0]:
            stats.boundary_raw = (float(requested.max()), names[int(requested.argmax())])
        if sent.max() > stats.boundary_sent[0]:
            stats.boundary_sent = (float(sent.max()), names[int(sent.argmax())])

    def close(self) -> None:
        self._pool.shutdown(wait=True)
        sys.setswitchinterval(self._switch_interval)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
