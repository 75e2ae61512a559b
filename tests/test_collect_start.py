"""`collect`'s episode starts in the real MuJoCo sim: the prompt drawn from the task's paraphrases by seed and
recorded with the frames, and a share of the episodes starting where `run --robot`'s approach leaves the arms (home,
each joint off it within the approach's settle tolerance), which the scripted expert solves from where it stands."""

import numpy as np
import pytest
from typer.testing import CliRunner

from kinrt_edge.cli import app
from kinrt_edge.core.start_tolerance import start_tolerance
from kinrt_edge.core.tasks import TASK_NAMES, paraphrase_for
from kinrt_edge.data.dataset import DatasetError, DemoDataset
from kinrt_edge.safety.robot_model import load_robot_model
from kinrt_edge.sim.collect import Start, collect, record_episode
from kinrt_edge.sim.env import DIYRobotSim

TASK = "press_button"  # the shortest expert script
SIZE = 8  # the frames are not what these tests look at
SEEDS = (0, 1)  # per task; every task's rate over seeds 0-9 is in RESULTS.md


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


def test_the_share_of_approach_starts_and_their_poses_are_drawn_per_seed_within_the_tolerance():
    home, tolerance = load_robot_model().home, start_tolerance()
    assert not any(Start(from_approach=0.0).pose(s, home) is not None for s in range(200))
    share = Start(from_approach=0.3)
    drawn = [share.pose(s, home) is not None for s in range(1000)]
    assert drawn == [share.pose(s, home) is not None for s in range(1000)] and 0.25 < np.mean(drawn) < 0.35
    poses = np.array([Start(from_approach=1.0).pose(s, home) for s in range(300)])
    np.testing.assert_array_equal(poses[7], Start(from_approach=1.0).pose(7, home))  # the same seed, the same pose
    off = (poses - home) / tolerance
    assert np.all(np.abs(off) <= 1.0)  # within the tolerance the approach settles to, grippers' 2 mm included
    assert np.all(np.abs(off).max(axis=0) > 0.9) and np.all(np.abs(off.mean(axis=0)) < 0.15)  # spread over all of it
    assert len({tuple(p) for p in poses}) == len(poses)
    for bad in (dict(from_approach=1.5), dict(from_approach=float("nan")), dict(prompts="v2")):
        with pytest.raises(DatasetError):
            Start(**bad)


@pytest.mark.parametrize("task", TASK_NAMES)
def test_an_episode_from_an_approach_start_starts_there_still_and_the_expert_solves_the_task_from_it(task):
    start, tolerance = Start(from_approach=1.0), start_tolerance()
    with DIYRobotSim(task, image_size=SIZE) as sim:
        robot = sim.robot
        for seed in SEEDS:
            pose = start.pose(seed, robot.home)
            episode = record_episode(sim, seed, paraphrase_for(task, seed), pose)
            assert episode.success, f"{task}: the expert fails from an approach start with seed {seed}"
            first = episode.state[0].astype(float)
            np.testing.assert_allclose(first, pose, atol=1e-6)  # frame 0: the arms still where they were put
            assert np.all(np.abs(first - robot.home) <= tolerance + 1e-6) and np.abs(first - robot.home).max() > 1e-3
            # the script starts from there: its first target next to the start, not home, and every step within the
            # URDF's velocity limits
            assert np.abs(episode.actions[0] - first).max() < 0.25 * np.abs(robot.home - first).max(), task
            speed = np.abs(np.diff(np.vstack([first, episode.actions]), axis=0)) * sim.control_hz
            assert np.all(speed <= robot.velocity + 1e-6), f"{task}: a jump of {speed.max():.3f}/s"


def test_collect_cli_takes_the_share_of_approach_starts_and_the_prompt_choice(tmp_path):
    out = tmp_path / "data"
    args = ["collect", "--task", TASK, "--episodes", "1", "--image-size", str(SIZE), "-o", str(out)]
    result = CliRunner().invoke(app, [*args, "--from-approach", "1", "--prompts", "paraphrases", "--seed", "1"])
    assert result.exit_code == 0, result.output
    (episode,) = DemoDataset(out).episodes
    assert episode.prompt == paraphrase_for(TASK, 1)
    first = DemoDataset(out).load_episode(0).state[0]
    np.testing.assert_allclose(first, Start(from_approach=1.0).pose(1, load_robot_model().home), atol=1e-6)
    bad = CliRunner().invoke(app, [*args, "--prompts", "v2"])
    assert bad.exit_code != 0 and "--prompts 'v2': choose one of paraphrases, canonical" in bad.output
