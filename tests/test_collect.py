"""`collect`: scripted experts in the real MuJoCo sim write a loadable demonstration dataset."""

import numpy as np
from typer.testing import CliRunner

from kinrt_edge.cli import app
from kinrt_edge.core.joints import CAMERA_NAMES, NUM_JOINTS
from kinrt_edge.core.tasks import DEMO_PROMPTS, PROMPTS, resolve_tasks
from kinrt_edge.data.dataset import DemoDataset
from kinrt_edge.safety.robot_model import load_robot_model
from kinrt_edge.sim.collect import collect, record_episode
from kinrt_edge.sim.env import DIYRobotSim
from kinrt_edge.sim.tasks import TASK_NAMES
from kinrt_edge.sim.tasks.press_button import PressButton

TASK = "press_button"  # the shortest expert script


def test_collected_episodes_load_with_frames_state_and_targets(tmp_path):
    tallies = collect(tmp_path / "data", [TASK], 2, image_size=32, seed=0)
    assert tallies[TASK].kept == 2 and tallies[TASK].attempts >= 2
    dataset = DemoDataset(tmp_path / "data")
    assert dataset.meta.image_size == 32 and dataset.meta.control_hz == 20.0
    assert [(e.task, e.success) for e in dataset.episodes] == [(TASK, True)] * 2
    # new demonstrations carry the DIYRobot's own instruction, so a model trained on them is prompted like the real robot
    assert dataset.episodes[0].prompt == PressButton.prompt == PROMPTS[TASK] != DEMO_PROMPTS[TASK]

    robot = load_robot_model()
    episode = dataset.load_episode(0)
    assert episode.num_frames > 20
    np.testing.assert_allclose(episode.state[0], robot.home, atol=1e-3)  # frame 0 is read before any step
    assert np.all(episode.actions >= robot.lower - 1e-6) and np.all(episode.actions <= robot.upper + 1e-6)
    for camera in CAMERA_NAMES:
        frames = episode.images[camera]
        assert frames.shape == (episode.num_frames, 32, 32, 3) and frames.dtype == np.uint8
    # Frames are rendered every step: the overhead view and the pressing hand's wrist view change.
    travel = np.abs(episode.state - episode.state[0]).max(axis=0)  # (14,)
    moving_wrist = "left_wrist_0_rgb" if travel[:6].max() > travel[7:13].max() else "right_wrist_0_rgb"
    for camera in ("base_0_rgb", moving_wrist):
        change = np.abs(episode.images[camera].astype(int) - episode.images[camera][:1]).mean(axis=(1, 2, 3))
        assert change.max() > 1.0, f"{camera} never changed"
    frame = dataset.frame(0)
    assert frame.action_chunk.shape == (50, NUM_JOINTS)


def test_same_seed_replays_the_same_episode_and_collection_resumes(tmp_path):
    collect(tmp_path / "data", [TASK], 1, image_size=16, seed=5)
    first = DemoDataset(tmp_path / "data").load_episode(0)
    with DIYRobotSim(TASK, image_size=16) as sim:
        replay = record_episode(sim, 5)
    np.testing.assert_array_equal(replay.actions, first.actions)
    np.testing.assert_array_equal(replay.images["base_0_rgb"], first.images["base_0_rgb"])

    tallies = collect(tmp_path / "data", [TASK], 2, image_size=16, seed=5)  # one more, not two
    assert tallies[TASK].attempts == 1 and tallies[TASK].kept == 2
    assert [e.seed for e in DemoDataset(tmp_path / "data").episodes] == [5, 6]


def test_episode_is_cut_at_the_task_budget_and_flagged_failed():
    class ShortPress(PressButton):
        max_steps = 6  # far too short to reach the button

    with DIYRobotSim(ShortPress(), image_size=16) as sim:
        episode = record_episode(sim, 0)
    assert episode.num_frames == 6 and not episode.success


def test_collect_command_and_its_errors(tmp_path):
    assert resolve_tasks("all") == TASK_NAMES
    runner = CliRunner()
    out = tmp_path / "data"
    run = runner.invoke(app, ["collect", "--task", TASK, "--episodes", "1", "-o", str(out), "--image-size", "16"])
    assert run.exit_code == 0, run.output
    assert len(DemoDataset(out)) == DemoDataset(out).episodes[0].num_frames > 0

    bad_task = runner.invoke(app, ["collect", "--task", "juggle", "-o", str(tmp_path / "x")])
    assert bad_task.exit_code == 2 and "unknown task 'juggle'" in " ".join(bad_task.output.split())
    other_size = runner.invoke(app, ["collect", "--task", TASK, "--episodes", "1", "-o", str(out)])
    assert other_size.exit_code == 1 and "differs" in other_size.output
