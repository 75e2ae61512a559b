"""The five tasks: seeded resets, success tests reachable by the scripted expert, and not by doing nothing."""

import numpy as np
import pytest

from kinrt_edge.core.config import preset
from kinrt_edge.core.errors import ConfigError
from kinrt_edge.core.tasks import DEMO_PROMPTS, PROMPTS, prompt_for
from kinrt_edge.core.tokenizer import BYTE_OFFSET, DEFAULT
from kinrt_edge.sim.env import DIYRobotSim
from kinrt_edge.sim.expert import ScriptedExpert, scripted_episode
from kinrt_edge.sim.tasks import TASK_NAMES, get_task

SEEDS = (0, 1, 2)


@pytest.fixture(scope="module", params=TASK_NAMES)
def sim(request):
    with DIYRobotSim(request.param) as sim:
        yield sim


def object_state(sim):
    return sim.data.qpos.copy(), sim.data.mocap_pos.copy()


# The DIYRobot's own v3 prompts, task ids 0..4 (facts file section 7): the spec, so compared verbatim.
DIYROBOT_PROMPTS = (
    "Pick up the black pen, perform a right-to-left handover, and insert the pen into the black pen holder on the left side.",
    "Put the pill box into the center of the notebook.",
    "Perform a 90-degree clockwise rotation of the screwdriver using the right arm.",
    "Pull the pill box onto the black pad beside it.",
    "Press the green button once to switch the indicator light from green to red.",
)


def test_the_paper_five_tasks_with_the_diyrobot_prompts():
    assert TASK_NAMES == ("handover_pen", "pick_box", "rotate_screwdriver", "pull_bottle", "press_button")
    assert tuple(get_task(name).prompt for name in TASK_NAMES) == DIYROBOT_PROMPTS
    assert tuple(PROMPTS.values()) == DIYROBOT_PROMPTS and set(DEMO_PROMPTS) == set(TASK_NAMES)
    with pytest.raises(ConfigError, match="unknown task"):
        get_task("fold_laundry")


def test_a_bundle_prompts_each_task_as_it_was_trained_else_as_the_diyrobot():
    assert prompt_for("pick_box", DEMO_PROMPTS) == "pick up the box and place it on the book"
    assert prompt_for("pick_box", None) == prompt_for("pick_box", {"press_button": "press it"}) == DIYROBOT_PROMPTS[1]


@pytest.mark.parametrize("name", ["tiny", "demo"])
def test_every_diyrobot_prompt_fits_the_small_presets_as_words(name):
    cfg = preset(name)
    for prompt in DIYROBOT_PROMPTS:
        needs = DEFAULT.length(prompt, cfg.prompt_state_tokens)  # template and 14 state tokens included
        assert cfg.prompt_state_tokens == 14 and needs <= cfg.max_tokens, (prompt, needs)
        tokens, mask = DEFAULT.tokenize(prompt, cfg.max_tokens, np.zeros(14))
        assert mask.sum() == needs
        # every word is in the vocabulary: no UTF-8 byte fallback
        assert all(not BYTE_OFFSET <= t < BYTE_OFFSET + 256 for t in DEFAULT.encode_text(prompt)), prompt


def test_reset_is_seeded(sim):
    sim.reset(5)
    first = object_state(sim)
    sim.reset(6)
    other = object_state(sim)
    sim.reset(5)
    again = object_state(sim)
    np.testing.assert_array_equal(first[0], again[0])
    np.testing.assert_array_equal(first[1], again[1])
    assert not (np.allclose(first[0], other[0]) and np.allclose(first[1], other[1]))
    np.testing.assert_allclose(sim.read_state(), sim.robot.home, atol=2e-3)


@pytest.mark.parametrize("seed", SEEDS)
def test_scripted_expert_succeeds(sim, seed):
    steps = 0
    for targets in scripted_episode(sim, seed):
        assert targets.shape == (14,)
        sim.send_targets(targets)
        steps += 1
    assert sim.succeeded, f"{sim.task.name} seed {seed}: expert did not reach the goal in {steps} steps"
    assert steps < sim.task.max_steps
    assert sim.warnings() == {}


def test_doing_nothing_fails(sim):
    sim.reset(0)
    hold = sim.read_state()
    for _ in range(sim.task.max_steps // 2):
        sim.send_targets(hold)
    assert not sim.succeeded


def test_expert_is_deterministic_per_seed_and_varies_across_seeds():
    with DIYRobotSim("press_button") as sim:
        runs = []
        for seed in (3, 3, 4):
            sim.reset(seed)
            trajectory = []
            for targets in ScriptedExpert(sim, seed):
                sim.send_targets(targets)
                trajectory.append(targets)
            runs.append(np.array(trajectory))
        np.testing.assert_array_equal(runs[0], runs[1])
        assert runs[0].shape != runs[2].shape or not np.allclose(runs[0], runs[2])
