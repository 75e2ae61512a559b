"""The DIYRobot benchmark's five tasks by name, with their language instructions (the paper's tasks).

Written here, not in the sim, so the robot side and the CLI know the task names and prompts
without importing MuJoCo; `kinrt_edge.sim.tasks` builds each task's scene from the same names.
"""

from __future__ import annotations

from collections.abc import Mapping

from kinrt_edge.core.errors import ConfigError
from kinrt_edge.core.text import shorten

# The DIYRobot's own instructions (LH/diyrobot_pi05_policy_tasks_v3.sh, paraphrase 0 of each task; facts file section 7),
# so a policy trained on the real robot's recordings is prompted the same way in the sim. Task ids 0..4 in this order.
# Where the sim scene differs from the real task's wording (the policy still gets the real wording):
#   handover_pen: the sim's left hand passes a blue pen to the right hand (left-to-right) and there is no pen holder;
#   pick_box: the sim has an upright red box and a blue "book" (real: a pill box and a notebook);
#   rotate_screwdriver: the sim's right hand lifts it and turns it by more than 60 degrees, in either direction;
#   pull_bottle: the paper's "Pull Bottle"; the sim drags a bottle off a grey pad into a green region;
#   press_button: the sim's button is red and has no indicator light (real: a green button).
PROMPTS: dict[str, str] = {
    "handover_pen": "Pick up the black pen, perform a right-to-left handover, and insert the pen into the black pen holder on the left side.",
    "pick_box": "Put the pill box into the center of the notebook.",
    "rotate_screwdriver": "Perform a 90-degree clockwise rotation of the screwdriver using the right arm.",
    "pull_bottle": "Pull the pill box onto the black pad beside it.",
    "press_button": "Press the green button once to switch the indicator light from green to red.",
}
# The short demo prompts the shipped default bundle (kinrt_edge/assets/default_bundle) was trained with; its
# manifest lists them as its `task_prompts`, so it keeps being prompted the way it learned.
DEMO_PROMPTS: dict[str, str] = {
    "handover_pen": "pick up the pen with the left arm and hand it over to the right arm",
    "pick_box": "pick up the box and place it on the book",
    "rotate_screwdriver": "pick up the screwdriver and rotate it",
    "pull_bottle": "pull the bottle into the green region",
    "press_button": "press the button",
}
TASK_NAMES: tuple[str, ...] = tuple(PROMPTS)
ALL = "all"


def resolve_tasks(spec: str) -> tuple[str, ...]:
    """``'all'`` or comma-separated task names -> task names; an unknown name is a ConfigError naming the valid ones."""
    if spec.strip() == ALL:
        return TASK_NAMES
    names = tuple(name.strip() for name in spec.split(",") if name.strip())
    unknown = [n for n in names if n not in PROMPTS]
    if unknown or not names:
        typed = ", ".join(repr(shorten(n)) for n in unknown) or repr(shorten(spec))  # a pasted wall of text stays one line
        raise ConfigError(f"unknown task {typed}; choose one of {', '.join(TASK_NAMES)} (or 'all')")
    return names


def prompt_for(task: str, task_prompts: Mapping[str, str] | None = None) -> str:
    """The instruction for a sim task: the one the bundle was trained with (its manifest's ``task_prompts``) when it
    lists this task, else the DIYRobot's. A policy prompted with words it never saw acts on noise."""
    if task_prompts and task_prompts.get(task):
        return task_prompts[task]
    if task not in PROMPTS:
        raise ConfigError(f"unknown task {shorten(task)!r}; choose one of {', '.join(TASK_NAMES)}")
    return PROMPTS[task]


def recorded_prompt(task: str, recorded: str, task_prompts: Mapping[str, str] | None = None) -> str:
    """The prompt to give a bundle with a recorded frame: for the sim's tasks the one the bundle was trained with
    (`prompt_for`: a dataset recorded since may carry other words for the same task), for any other the recording's."""
    return prompt_for(task, task_prompts) if task in PROMPTS else recorded
