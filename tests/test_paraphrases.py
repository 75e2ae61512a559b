"""The DIYRobot's paraphrases (core/tasks.py): each task's v3 list, every one within the demo preset's token budget as
words, and the one an episode is recorded with a function of its seed."""

import numpy as np
import pytest

from kinrt_edge.core.config import preset
from kinrt_edge.core.errors import ConfigError
from kinrt_edge.core.tasks import DEMO_PROMPTS, PARAPHRASES, PROMPTS, TASK_NAMES, paraphrase_for, task_of_prompt
from kinrt_edge.core.tokenizer import BYTE_OFFSET, DEFAULT

ALL = [(task, p) for task in TASK_NAMES for p in PARAPHRASES[task]]


def test_each_task_has_its_own_prompt_first_and_at_least_three_distinct_paraphrases():
    assert tuple(PARAPHRASES) == TASK_NAMES
    for task, variants in PARAPHRASES.items():
        assert variants[0] == PROMPTS[task] and len(set(variants)) == len(variants) >= 3, task
    # no paraphrase names two tasks: a recorded prompt tells its task (a LeRobot dataset without kinrt/task)
    assert len({p for _, p in ALL}) == len(ALL)
    assert all(task_of_prompt(p) == task for task, p in ALL)
    assert task_of_prompt(DEMO_PROMPTS["pick_box"]) == "pick_box" and task_of_prompt("fold the laundry") is None


@pytest.mark.parametrize(("task", "prompt"), ALL)
def test_every_paraphrase_fits_the_demo_preset_with_the_state_and_no_byte_fallback(task, prompt):
    cfg = preset("demo")
    needs = DEFAULT.length(prompt, cfg.prompt_state_tokens)  # template and one token per joint included
    assert cfg.prompt_state_tokens == 14 and needs <= cfg.max_tokens, (prompt, needs, cfg.max_tokens)
    tokens, mask = DEFAULT.tokenize(prompt, cfg.max_tokens, np.zeros(14))
    assert int(mask.sum()) == needs and not mask[needs:].any()
    assert all(not BYTE_OFFSET <= t < BYTE_OFFSET + 256 for t in DEFAULT.encode_text(prompt)), prompt


def test_the_paraphrase_of_an_episode_is_its_seeds_and_they_take_turns():
    for task, variants in PARAPHRASES.items():
        n = len(variants)
        drawn = [paraphrase_for(task, seed) for seed in range(3 * n)]
        assert drawn == [paraphrase_for(task, seed) for seed in range(3 * n)]  # the same seed, the same prompt
        assert drawn[0] == PROMPTS[task] and set(drawn[:n]) == set(variants) and drawn[n : 2 * n] == drawn[:n]
    with pytest.raises(ConfigError, match="unknown task 'fold_laundry'"):
        paraphrase_for("fold_laundry", 0)
