"""`collect`'s episode starts in the real MuJoCo sim: the prompt drawn from the task's paraphrases by seed and
recorded with the frames, and a share of the episodes starting at the robot's rest pose (where `run --robot` finds
the arms before its approach), which the scripted expert still solves."""

import numpy as np
import pytest
from typer.testing import CliRunner

from firmware_bridge.motor_table import MotorTable
from kinrt_edge.cli import app
from kinrt_edge.core.joints import JOINT_NAMES
from kinrt_edge.core.tasks import TASK_NAMES, paraphrase_for
from kinrt_edge.data.dataset import DatasetError, DemoDataset
from kinrt_edge.robot.calibration_store import robot_table_path
from kinrt_edge.safety.robot_model import load_robot_model
from kinrt_edge.sim.collect import Start, collect, record_episode
from kinrt_edge.sim.env import DIYRobotSim, robot_rest_pose
from kinrt_edge.sim.expert import AT_HOME

TASK = "press_button"  # the shortest expert script
SIZE = 8  # the frames are not what these tests look at


def test_each_episode_records_the_paraphrase_its_seed_draws_and_a_second_collection_repeats_them(tmp_path):
    for out in ("a", "b"):
        tallies = collect(tmp_path / out, [TASK], 3, image_size=SIZE, seed=4)
        assert tallies[TASK].kept == 3
    a, b = DemoDataset(tmp_path / "a"), DemoDataset(tmp_path / "b")
    recorded = [(e.seed, e.prompt) for e in a.episodes]
    assert recorded == [(e.seed, e.prompt) for e in b.episodes]
    assert recorded == [(s, paraphrase_for(TASK, s)) for s in (4, 5, 6)] and len({p for _, p in recorded}) == 3
    for i in range(0, len(a), 7):  # what training reads per frame
        assert a.frame(i).prompt == paraphrase_for(TASK, a.episodes[a.locate(i)[0]].seed)
    canonical = collect(tmp_path / "c", [TASK], 1, image_size=SIZE, seed=4, prompts="canonical")
    assert canonical[TASK].kept == 1 and DemoDataset(tmp_path / "c").episodes[0].prompt == paraphrase_for(TASK, 0)


def test_the_share_of_episodes_from_rest_is_drawn_per_seed():
    assert not any(Start(from_rest=0.0).starts_from_rest(s) for s in range(200))
    assert all(Start(from_rest=1.0).starts_from_rest(s) for s in range(200))
    share = Start(from_rest=0.3)
    drawn = [share.starts_from_rest(s) for s in range(1000)]
    assert drawn == [share.starts_from_rest(s) for s in range(1000)] and 0.25 < np.mean(drawn) < 0.35
    for bad in (dict(from_rest=1.5), dict(from_rest=float("nan")), dict(prompts="v2")):
        with pytest.raises(DatasetError):
            Start(**bad)


def test_the_rest_pose_is_the_shipped_tables_and_the_urdf_takes_it():
    rest = robot_rest_pose()
    for table in (MotorTable.default(), MotorTable.load(robot_table_path("diyrobot", None))):
        assert table.rest_pose(JOINT_NAMES) == tuple(rest)  # both shipped tables: the sim's choice is not arbitrary
    robot = load_robot_model()
    assert np.all(rest >= robot.lower) and np.all(rest <= robot.upper)
    assert np.abs(rest - robot.home).max() > 10 * AT_HOME  # far from where the sim's episodes otherwise start


@pytest.mark.parametrize("task", TASK_NAMES)
def test_an_episode_from_rest_starts_there_approaches_home_and_the_expert_solves_the_task(task):
    rest, seed = robot_rest_pose(), 0
    with DIYRobotSim(task, image_size=SIZE) as sim:
        episode = record_episode(sim, seed, paraphrase_for(task, seed), rest)
        home = sim.robot.home
    assert episode.success, f"{task}: the expert fails from the rest pose with seed {seed}"
    np.testing.assert_allclose(episode.state[0], rest, atol=1e-6)  # frame 0: the arms still at rest
    # the approach: the commanded targets run straight (every joint together) to home, then the task's script
    reached = int(np.argmax(np.abs(episode.actions - home).max(axis=1) < 1e-6))  # the targets are stored as float32
    path = episode.actions[: reached + 1]
    moving = np.abs(home - rest) > 1e-3
    progress = (path - rest)[:, moving] / (home - rest)[moving]
    assert reached > 0 and np.allclose(progress, progress[:, :1], atol=1e-6) and np.all(np.diff(progress[:, 0]) >= 0)
    speed = np.abs(np.diff(np.vstack([rest, path]), axis=0)) * sim.control_hz
    assert np.all(speed <= sim.robot.velocity + 1e-9)  # within the URDF's velocity limits


def test_collect_cli_takes_the_share_from_rest_and_the_prompt_choice(tmp_path):
    out = tmp_path / "data"
    args = ["collect", "--task", TASK, "--episodes", "1", "--image-size", str(SIZE), "-o", str(out)]
    result = CliRunner().invoke(app, [*args, "--from-rest", "1", "--prompts", "paraphrases", "--seed", "1"])
    assert result.exit_code == 0, result.output
    (episode,) = DemoDataset(out).episodes
    assert episode.prompt == paraphrase_for(TASK, 1)
    np.testing.assert_allclose(DemoDataset(out).load_episode(0).state[0], robot_rest_pose(), atol=1e-6)
    bad = CliRunner().invoke(app, [*args, "--prompts", "v2"])
    assert bad.exit_code != 0 and "--prompts 'v2': choose one of paraphrases, canonical" in bad.output
