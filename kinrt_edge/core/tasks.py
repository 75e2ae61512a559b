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
# Every paraphrase of each task, the DIYRobot's v3 table verbatim: the ten PROMPT_VARIANTS per task of the public KinRT
# code (gleeacast/KinRT, hardware/diyrobot/lower_host/diyrobot_pi05_policy_tasks_v3.sh, read at commit a22197b6), in
# its order, so paraphrase 0 is PROMPTS. The real robot's launcher picks one with PROMPT_VARIANT (canonical, random or
# an index); `kinrt-edge collect` draws one per episode (`paraphrase_for`) so a bundle trained on them takes them all.
PARAPHRASES: dict[str, tuple[str, ...]] = {
    "handover_pen": (
        PROMPTS["handover_pen"],
        "Pick up the black pen with the right arm, pass it to the left arm, and place it into the black holder on the left.",
        "Use the right gripper to grasp the black pen, hand it over to the left gripper, then insert it into the black pen holder.",
        "Take the black pen using the right hand. Transfer it to the left hand and put it in the left-side black pen holder.",
        "Perform a right-to-left handover of the black pen and insert the pen into the black holder on the left.",
        "Grasp the black pen on the right, give it to the left arm, and seat it in the black pen holder.",
        "Move the black pen from the right arm to the left arm, then place it in the black holder to the left.",
        "With the right arm, pick up the black pen; pass it to the left arm and put it into the left black pen holder.",
        "Hand the black pen from right to left, then insert it into the black pen holder on the left.",
        "Pick the black pen, transfer it across to the left gripper, and deposit it in the left-side black holder.",
    ),
    "pick_box": (
        PROMPTS["pick_box"],
        "Move the pill box to the center of the notebook.",
        "Place the pill box in the middle of the notebook.",
        "Pick up the pill box and set it down at the notebook's center.",
        "Relocate the pill box onto the center area of the notebook.",
        "Put the pill container in the center of the notebook.",
        "Grasp the pill box and position it in the middle of the notebook.",
        "Transfer the pill box to the notebook and place it centrally.",
        "Set the pill box down on the notebook's central region.",
        "Take the pill box and place it at the center of the notebook.",
    ),
    "rotate_screwdriver": (
        PROMPTS["rotate_screwdriver"],
        "Use the right arm to turn the screwdriver 90 degrees clockwise.",
        "Rotate the screwdriver clockwise by a quarter turn with the right arm.",
        "With the right hand, make a 90-degree clockwise rotation of the screwdriver.",
        "Turn the screwdriver one quarter turn clockwise using the right arm.",
        "Use the right gripper to rotate the screwdriver 90 degrees in the clockwise direction.",
        "Give the screwdriver a clockwise quarter-turn with the right arm.",
        "Rotate the screwdriver to the right by 90 degrees.",
        "Using the right arm, twist the screwdriver clockwise through 90 degrees.",
        "Perform a right-arm clockwise quarter-turn of the screwdriver.",
    ),
    "pull_bottle": (
        PROMPTS["pull_bottle"],
        "Pull the pill box onto the adjacent black pad.",
        "Drag the pill box onto the black pad beside it.",
        "Move the pill box by pulling it onto the nearby black pad.",
        "Pull the pill container onto the black pad next to it.",
        "Bring the pill box onto the neighboring black pad.",
        "Use a pulling motion to place the pill box onto the black pad.",
        "Draw the pill box over to the black pad beside it.",
        "Pull the pill box from its current position onto the adjacent black pad.",
        "Slide the pill box onto the black pad next to it.",
    ),
    "press_button": (
        PROMPTS["press_button"],
        "Press the green button once so that the indicator changes from green to red.",
        "Push the green button one time to switch the light from green to red.",
        "Turn the indicator red by pressing the green button once.",
        "Press the green control once and change the indicator light from green to red.",
        "Make the light change from green to red with a single press of the green button.",
        "Tap the green button once to set the indicator to red.",
        "Use one press on the green button to switch the indicator light to red.",
        "Single-press the green button until the green indicator becomes red.",
        "Press the green button a single time, causing the light to turn red.",
    ),
}
TASK_NAMES: tuple[str, ...] = tuple(PROMPTS)
ALL = "all"
PROMPT_CHOICES = ("paraphrases", "canonical")  # what `collect --prompts` records: a paraphrase per seed, or PROMPTS


def paraphrase_for(task: str, seed: int) -> str:
    """The paraphrase an episode of ``task`` with ``seed`` is recorded with: they take turns (seed modulo their count),
    so consecutive seeds cover them evenly and seed 0 gets PROMPTS' wording."""
    if task not in PARAPHRASES:
        raise ConfigError(f"unknown task {shorten(task)!r}; choose one of {', '.join(TASK_NAMES)}")
    variants = PARAPHRASES[task]
    return variants[int(seed) % len(variants)]


def task_of_prompt(prompt: str) -> str | None:
    """The sim task a recorded prompt belongs to (any paraphrase, or the shipped bundle's demo prompt), else None."""
    return _TASK_OF_PROMPT.get(prompt)


_TASK_OF_PROMPT = {p: t for t, variants in PARAPHRASES.items() for p in (DEMO_PROMPTS[t], *variants)}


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
