"""The chunk executor on the real simulator and safety layer, driven by chunks replayed from an expert.

The replay source answers each observation with the expert's next targets,
found by the exact joint state it was observed in. If the executor joined a
chunk at the wrong index (a latency-compensation bug), the states would drift
from the recording and the lookup would fail; if it joins right, the sim
replays the demonstration bit for bit and the task succeeds.
"""

import json
import time
from dataclasses import dataclass

import numpy as np
import pytest

from kinrt_edge.core.errors import ConfigError, RobotMismatchError
from kinrt_edge.core.joints import CAMERA_NAMES, JOINT_NAMES
from kinrt_edge.runtime.chunk_execution import ChunkExecution
from kinrt_edge.runtime.executor import ChunkExecutor, check_policy_fits
from kinrt_edge.safety import SafetyLayer
from kinrt_edge.sim.env import DIYRobotSim
from kinrt_edge.sim.expert import scripted_episode

TASK, SEED = "press_button", 0


@dataclass
class Manifest:
    joint_names: tuple = JOINT_NAMES
    camera_names: tuple = CAMERA_NAMES
    horizon: int = 50
    action_dim: int = 14
    control_hz: float = 20.0
    image_size: int = 32


@dataclass
class Output:
    actions: np.ndarray
    expert: int = 0
    router_probs: np.ndarray = None
    timings_ms: dict = None


class ReplayChunks:
    """Serves the recorded expert: the chunk that follows the observed state."""

    def __init__(self, states, targets, manifest=None, delay_s=0.0, poison=False, exact=True, max_delay=0):
        self.states, self.targets, self.exact = states, targets, exact
        self.manifest = manifest or Manifest()
        self.delay_s, self.poison = delay_s, poison
        self.max_delay = max_delay  # > 0: takes committed actions, as a bundle with real-time chunking does
        self.prompts, self.committed = [], []

    def infer(self, images, prompt, state, seed=None, committed=None):
        if committed is not None:
            self.committed.append((len(self.prompts), np.array(committed)))
        assert set(images) == set(self.manifest.camera_names)
        assert all(im.shape == (32, 32, 3) for im in images.values())
        self.prompts.append(prompt)
        time.sleep(self.delay_s)
        if self.exact:
            matches = np.flatnonzero(np.all(self.states == state, axis=1))
            assert len(matches) == 1, "observed a state the demonstration never had: the executor drifted"
            k = matches[0]
        else:  # the robot was allowed to leave the demonstration: continue from the nearest state
            k = int(np.argmin(np.abs(self.states - state).sum(axis=1)))
        chunk = self.targets[k : k + self.manifest.horizon]
        chunk = np.vstack([chunk, np.repeat(chunk[-1:], self.manifest.horizon - len(chunk), 0)])  # (H, 14)
        if committed is not None:  # what the robot runs before this chunk takes over is what it starts with
            np.testing.assert_array_equal(committed, chunk[: len(committed)])
        if self.poison:
            chunk = chunk.copy()
            chunk[5, 3] = np.nan
        return Output(chunk.astype(np.float32).astype(np.float64), 0, np.ones(4) / 4, {"total": 0.1})


@pytest.fixture(scope="module")
def demonstration():
    """States seen before, and targets sent at, every tick of one expert episode."""
    with DIYRobotSim(TASK, image_size=32) as sim:
        states, targets = [], []
        for q in scripted_episode(sim, SEED):
            q = q.astype(np.float32).astype(np.float64)  # what a float32 policy output can express
            states.append(sim.read_state())
            targets.append(q)
            sim.send_targets(q)
        assert sim.succeeded
    return np.array(states), np.array(targets)


@pytest.fixture
def sim():
    with DIYRobotSim(TASK, image_size=32) as sim:
        sim.reset(SEED)
        yield sim


def run(sim, policy, steps, realtime=False, actions=10, lead=2, max_rejected_chunks=3, **options):
    """``options``: ChunkExecution's fields besides the actions per chunk and the delay; no crossfade unless given."""
    sent = []
    chunks = ChunkExecution(actions_per_chunk=actions, delay=lead, **{"crossfade": 0, **options})
    with ChunkExecutor(
        policy, sim, SafetyLayer(20.0), control_hz=20.0, chunks=chunks, realtime=realtime, max_rejected_chunks=max_rejected_chunks
    ) as executor:
        stats = executor.run_episode(
            "press the button", steps, stop_when=lambda: sim.succeeded, on_step=lambda tick, target: sent.append(target.copy())
        )
    return stats, np.array(sent)


@pytest.mark.parametrize("actions,lead", [(10, 2), (7, 0), (25, 5)])
def test_replayed_chunks_reproduce_the_demonstration(demonstration, sim, actions, lead):
    states, targets = demonstration
    stats, sent = run(sim, ReplayChunks(states, targets), len(targets) + 5, actions=actions, lead=lead)
    assert sim.succeeded
    np.testing.assert_array_equal(sent, targets[: len(sent)])
    assert stats.interventions == {} and stats.rejected_chunks == 0
    assert stats.chunks == 1 + (len(sent) - 1) // actions
    assert stats.late_steps == 0 and stats.starved_steps == 0
    assert stats.boundary_sent[0] <= SafetyLayer(20.0).max_step.max()


@pytest.mark.parametrize("actions,lead", [(10, 2), (25, 10)])
def test_the_actions_run_during_the_delay_are_committed_to_the_policy(demonstration, sim, actions, lead):
    """Real-time chunking: each chunk after the first is asked to continue the `lead` targets still to run."""
    states, targets = demonstration
    policy = ReplayChunks(states, targets, max_delay=8)
    stats, sent = run(sim, policy, len(targets) + 5, actions=actions, lead=lead, rtc=True)
    assert sim.succeeded
    np.testing.assert_array_equal(sent, targets[: len(sent)])  # (ReplayChunks checks each commitment too)
    # every chunk after the first (and one still computing when the task was done) continued the committed actions
    assert len(policy.committed) == stats.committed_chunks >= stats.chunks - 1 >= 1
    assert {len(c) for _, c in policy.committed} == {min(lead, 8)}  # capped by the model's maximum delay
    assert stats.delays == [lead] * stats.committed_chunks


@pytest.mark.parametrize("rtc", [False, None], ids=["off", "default-for-an-inpainting-bundle"])
def test_without_rtc_nothing_is_committed(demonstration, sim, rtc):
    states, targets = demonstration
    policy = ReplayChunks(states, targets, max_delay=8)
    stats, _ = run(sim, policy, 40, rtc=rtc)
    assert policy.committed == [] and stats.committed_chunks == 0


def test_a_synchronous_robot_holds_still_for_the_imposed_delay(demonstration, sim):
    states, targets = demonstration
    policy = ReplayChunks(states, targets, exact=False)
    stats, sent = run(sim, policy, 60, actions=10, lead=4, synchronous=True)
    assert stats.waited_steps == 4 * (stats.chunks - 1) and stats.late_steps == 0
    np.testing.assert_array_equal(sent[:10], targets[:10])
    held = sent[10:14]
    assert np.all(held == sent[9]) and not np.all(sent[14] == sent[9])  # 4 ticks still, then the next chunk
    assert set(stats.delays) == {0}  # observed at the switch: nothing runs during the delay


class DisagreeingChunks(ReplayChunks):
    """The expert's chunks, each shifted on one joint by an offset that alternates in sign: consecutive chunks
    disagree by 2 x ``offset`` at every tick they share, as two samples of a policy may."""

    def __init__(self, states, targets, offset=0.01):
        super().__init__(states, targets, exact=False)
        self.offset, self.chunks = offset, []

    def infer(self, images, prompt, state, seed=None, committed=None):
        out = super().infer(images, prompt, state, seed)
        out.actions[:, 0] += self.offset * (-1) ** len(self.chunks)
        self.chunks.append(out.actions.copy())
        return out


@pytest.mark.parametrize("lead", [0, 3])
def test_a_crossfade_spreads_the_switch_over_k_ticks(demonstration, sim, lead):
    """With crossfade K, the K targets after a switch blend the running chunk into the new one linearly;
    then the new chunk runs as it is. Without it, the whole disagreement lands in one tick."""
    states, targets = demonstration
    actions, k = 10, 4
    policy = DisagreeingChunks(states, targets)
    stats, sent = run(sim, policy, 30, actions=actions, lead=lead, crossfade=k)
    assert stats.interventions == {}  # what was asked is what was sent
    old, new = policy.chunks[0], policy.chunks[1]
    weight = (np.arange(1, k + 1) / (k + 1))[:, None]
    blended = (1 - weight) * old[actions : actions + k] + weight * new[lead : lead + k]
    np.testing.assert_allclose(sent[actions : actions + k], blended, atol=1e-12)
    np.testing.assert_array_equal(sent[actions + k : 2 * actions], new[lead + k : lead + actions])
    # the largest jump asked for at a switch is 4/5 of the 0.02 rad disagreement smaller than the policy's own
    assert stats.boundary_policy[0] - stats.boundary_raw[0] == pytest.approx(0.016, abs=1e-3)
    stats, _ = run(sim, DisagreeingChunks(states, targets), 30, actions=actions, lead=lead)
    assert stats.boundary_raw[0] == stats.boundary_policy[0]


def test_chunks_that_agree_are_not_changed_by_a_crossfade_even_when_late(demonstration, sim):
    """Blending a chunk with one that agrees with it is the identity, also when the policy is late and the chunk is
    joined further in (the blend is aligned by tick, not by index)."""
    states, targets = demonstration
    policy = ReplayChunks(states, targets, delay_s=0.25, exact=False)  # 5 ticks at 20 Hz, lead 2
    stats, sent = run(sim, policy, 45, realtime=True, adaptive_delay=False, crossfade=6)
    assert stats.late_switches >= 1
    np.testing.assert_allclose(sent, targets[: len(sent)], atol=1e-9)


def test_a_synchronous_robot_does_not_crossfade(demonstration, sim):
    states, targets = demonstration
    policy = DisagreeingChunks(states, targets)
    stats, _ = run(sim, policy, 30, actions=10, lead=2, synchronous=True, crossfade=4)
    assert stats.boundary_raw[0] == stats.boundary_policy[0]
    with pytest.raises(ConfigError, match="crossfade must be a whole number >= 0"):
        ChunkExecution(crossfade=-1)


def test_in_real_time_the_delay_follows_the_measured_latency(demonstration, sim):
    states, targets = demonstration
    policy = ReplayChunks(states, targets, delay_s=0.2, exact=False, max_delay=49)  # 4 ticks at 20 Hz
    stats, _ = run(sim, policy, 80, realtime=True, actions=20, lead=1, rtc=True)
    # from the first chunk on (its own inference is measured too): p95 of ~200 ms (4 ticks, rounded up) + a tick
    assert stats.delays and all(5 <= lead <= 7 for lead in stats.delays)
    assert stats.summary()["delay"]["p95"] >= 5


def test_a_late_policy_is_joined_at_the_right_index(demonstration, sim):
    """Inference slower than the lead: the robot runs on the old chunk's tail, then joins the new one in step."""
    states, targets = demonstration
    policy = ReplayChunks(states, targets, delay_s=0.25)  # 5 ticks at 20 Hz, lead is 2 (and stays: not adapted)
    stats, sent = run(sim, policy, 45, realtime=True, adaptive_delay=False)
    assert stats.late_switches >= 1 and stats.late_steps >= 1
    np.testing.assert_array_equal(sent, targets[: len(sent)])
    summary = stats.summary()
    assert summary["control_period"]["paced"] and set(summary["control_period"]["jitter_ms"]) == {"p50", "p99"}


def test_a_starved_loop_holds_the_last_target(demonstration, sim):
    states, targets = demonstration
    policy = ReplayChunks(states, targets, manifest=Manifest(horizon=13), delay_s=0.5, exact=False)
    stats, sent = run(sim, policy, 30, realtime=True, adaptive_delay=False)
    assert stats.starved_steps >= 1
    held = np.flatnonzero(np.all(np.diff(sent, axis=0) == 0, axis=1))
    assert len(held) >= stats.starved_steps
    np.testing.assert_array_equal(sent[:13], targets[:13])  # the first chunk, executed to its end


def test_rejected_chunks_keep_the_robot_still(demonstration, sim):
    states, targets = demonstration
    start = sim.read_state()
    stats, sent = run(sim, ReplayChunks(states, targets, poison=True, exact=False), 12)
    assert stats.rejected_chunks == stats.chunks >= 1
    assert stats.interventions["non_finite"] == stats.chunks
    np.testing.assert_array_equal(sent, np.repeat(start[None], len(sent), 0))


def test_an_episode_of_rejected_chunks_ends_with_the_reason_instead_of_holding_for_ever(demonstration, sim):
    states, targets = demonstration
    start = sim.read_state()
    stats, sent = run(sim, ReplayChunks(states, targets, poison=True, exact=False), 60, max_rejected_chunks=3)
    assert stats.chunks == stats.rejected_chunks == 3 and stats.steps < 60
    assert stats.stopped_by.startswith("3 chunks in a row rejected") and "left_joint4" in stats.stopped_by  # the NaN's joint
    assert stats.summary()["stopped_by"] == stats.stopped_by
    np.testing.assert_array_equal(sent, np.repeat(start[None], len(sent), 0))  # held still until it ended


def test_without_a_limit_rejected_chunks_hold_until_the_step_budget(demonstration, sim):
    states, targets = demonstration
    stats, _ = run(sim, ReplayChunks(states, targets, poison=True, exact=False), 60, max_rejected_chunks=None)
    assert stats.steps == 60 and stats.chunks == stats.rejected_chunks > 3 and stats.stopped_by is None


def test_a_good_chunk_between_rejections_restarts_the_count(demonstration, sim):
    states, targets = demonstration
    policy = ReplayChunks(states, targets, exact=False)
    calls = iter(range(1000))
    poisoned = policy.infer

    def every_third_is_good(*args, **kwargs):
        policy.poison = next(calls) % 3 != 2  # two rejected, one good, ...
        return poisoned(*args, **kwargs)

    policy.infer = every_third_is_good
    stats, _ = run(sim, policy, 60, max_rejected_chunks=3)
    assert stats.stopped_by is None and stats.steps == 60 and stats.rejected_chunks >= 4


def test_episode_summary_is_json_with_the_loop_figures(demonstration, sim):
    states, targets = demonstration
    stats, _ = run(sim, ReplayChunks(states, targets), 30)
    summary = json.loads(json.dumps(stats.summary()))
    assert summary["steps"] == 30 and summary["chunks"] == 3
    assert {"infer", "safety", "observe", "total"} <= set(summary["latency_ms"])
    assert set(summary["latency_ms"]["safety"]) == {"p50", "p95"}
    assert summary["boundary_jump"]["sent_joint"] in JOINT_NAMES
    assert summary["control_period"] == {"nominal_ms": 50.0, "paced": False, "jitter_ms": None, "max_jitter_ms": None}
    assert summary["experts"] == {"0": 3}


def test_the_prompt_reaches_the_policy(demonstration, sim):
    states, targets = demonstration
    policy = ReplayChunks(states, targets)
    run(sim, policy, 5)
    assert policy.prompts == ["press the button"]


@pytest.mark.parametrize(
    "change,message",
    [
        (dict(joint_names=JOINT_NAMES[7:] + JOINT_NAMES[:7]), "different order"),
        (dict(joint_names=JOINT_NAMES[:7]), "7 joints, the robot has 14"),
        (dict(joint_names=JOINT_NAMES[:13] + ("right_wrist_extra",)), "does not have"),
        (dict(control_hz=50.0), "trained for 50 Hz"),
        (dict(horizon=20), "horizon of 20"),
        (dict(camera_names=("base_0_rgb", "top_rgb")), "cameras"),
    ],
)
def test_a_bundle_that_does_not_fit_is_refused(sim, change, message):
    with pytest.raises(RobotMismatchError, match=message):
        check_policy_fits(Manifest(**change), sim, 20.0, ChunkExecution(actions_per_chunk=25, delay=2))


def test_a_model_acting_in_more_dimensions_than_the_robot_has_joints_fits(sim):
    """openpi pads actions to 32: the runtime drops the padding, so only the joint names must match the robot."""
    check_policy_fits(Manifest(action_dim=32), sim, 20.0, ChunkExecution(actions_per_chunk=25, delay=2))


def test_the_delay_must_leave_room_in_the_chunk(sim):
    with pytest.raises(ConfigError, match="a delay of 5 ticks needs more actions per chunk"):
        ChunkExecution(actions_per_chunk=5, delay=5)
    with pytest.raises(RobotMismatchError, match="do not fit the policy's horizon of 50"):
        check_policy_fits(Manifest(), sim, 20.0, ChunkExecution(actions_per_chunk=40, delay=11))
    with pytest.raises(RobotMismatchError, match="safety layer"):
        ChunkExecutor(ReplayChunks(None, None), sim, SafetyLayer(10.0), control_hz=20.0)


class StalledWristCamera:
    """The sim, but the left wrist camera never delivers a fresh frame (as a stalled USB camera would)."""

    def __init__(self, sim, drop=("left_wrist_0_rgb",)):
        self.sim, self.drop = sim, drop

    def __getattr__(self, name):
        return getattr(self.sim, name)

    def read_images(self):
        return {c: im for c, im in self.sim.read_images().items() if c not in self.drop}


class RecordsCameras(ReplayChunks):
    def infer(self, images, prompt, state, seed=None):
        self.seen = getattr(self, "seen", []) + [set(images)]
        return super().infer({c: images.get(c, np.zeros((32, 32, 3), np.uint8)) for c in self.manifest.camera_names}, prompt, state, seed)


def test_a_stalled_camera_is_masked_not_fatal(demonstration, sim):
    policy = RecordsCameras(*demonstration, exact=False)
    stats, _ = run(StalledWristCamera(sim), policy, 30)
    assert stats.steps == 30 and stats.masked_camera_frames == len(policy.seen) >= stats.chunks >= 1  # one per observation
    assert all(seen == set(CAMERA_NAMES) - {"left_wrist_0_rgb"} for seen in policy.seen)


def test_no_fresh_camera_at_all_stops_with_a_clear_error(demonstration, sim):
    from kinrt_edge.core.errors import ObservationError

    with pytest.raises(ObservationError, match="no camera gave a fresh frame"):
        run(StalledWristCamera(sim, drop=CAMERA_NAMES), ReplayChunks(*demonstration, exact=False), 10)
