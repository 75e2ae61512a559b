"""`kinrt-edge train` on a dataset of paraphrases and of two start poses: every frame is tokenized with its own
episode's prompt, the bundle is prompted with the DIYRobot's own wording, and the robot is brought to the pose most
episodes start from, not halfway between the two."""

import numpy as np

from export.train import START_POSE_TOLERANCE, dataset_prompts, load_training_data, start_pose_of
from kinrt_edge.core.config import preset
from kinrt_edge.core.joints import CAMERA_NAMES
from kinrt_edge.core.tasks import PARAPHRASES, PROMPTS
from kinrt_edge.core.tokenizer import BOS, DEFAULT
from kinrt_edge.data.dataset import DatasetMeta, DemoDataset, DemoWriter, Episode
from kinrt_edge.safety.robot_model import load_robot_model
from kinrt_edge.sim.env import robot_rest_pose

SIZE = 32  # the tiny preset's


def write(root, episodes: list[tuple[str, str, np.ndarray]]) -> DemoDataset:
    """Short synthetic episodes, (task, prompt, first state) each."""
    writer = DemoWriter(root, DatasetMeta(control_hz=20.0, image_size=SIZE))
    rng = np.random.default_rng(0)
    for seed, (task, prompt, first) in enumerate(episodes):
        T = 12
        state = (first + np.linspace(0, 0.1, T)[:, None] * rng.normal(0, 1, 14)).astype(np.float32)
        images = {c: rng.integers(0, 256, (T, SIZE, SIZE, 3), dtype=np.uint8) for c in CAMERA_NAMES}
        writer.add(Episode(images, state, np.roll(state, -1, axis=0), task, prompt, seed, True))
    return DemoDataset(root)


def test_each_frame_is_tokenized_with_its_episodes_paraphrase_and_the_bundle_prompted_with_the_diyrobots(tmp_path):
    home = load_robot_model().home
    variants = PARAPHRASES["pick_box"]
    episodes = [("pick_box", variants[i], home) for i in (1, 2, 2, 0)] + [("press_button", PARAPHRASES["press_button"][3], home)]
    dataset = write(tmp_path / "d", episodes)
    # pick_box's most common prompt is paraphrase 2, but the DIYRobot's own is among them: run and eval send that one
    assert dataset_prompts(dataset) == {"pick_box": PROMPTS["pick_box"], "press_button": PARAPHRASES["press_button"][3]}
    cfg = preset("tiny")
    data = load_training_data(tmp_path / "d", None, cfg, cfg.horizon)
    first = 0
    for info in dataset.episodes:  # BOS, then the template with the episode's own words, then its state bins
        words = [BOS, *DEFAULT.encode_text(f"task: {info.prompt}, state:")]
        assert (data.tokens[first : first + info.num_frames, : len(words)] == words).all(), info.prompt
        first += info.num_frames
    assert first == len(data.tokens)


def test_the_start_pose_is_where_most_episodes_start_not_a_blend_with_the_rest_pose(tmp_path):
    home, rest = load_robot_model().home, robot_rest_pose()
    jitter = np.random.default_rng(1).uniform(-0.3, 0.3, (5, 14)) * START_POSE_TOLERANCE
    firsts = [home + jitter[0], rest, home + jitter[1], rest + jitter[2], home + jitter[3]]
    np.testing.assert_allclose(start_pose_of(firsts), np.mean([firsts[i] for i in (0, 2, 4)], axis=0))
    assert np.abs(np.mean(firsts, axis=0) - home).max() > 0.5  # what the mean of them all would have sent the robot to
    # and a dataset recorded so, read as training reads it
    dataset = write(tmp_path / "d", [("pick_box", PROMPTS["pick_box"], f) for f in firsts])
    cfg = preset("tiny")
    data = load_training_data(tmp_path / "d", None, cfg, cfg.horizon)
    assert len(dataset.episodes) == 5 and np.abs(data.start_pose - home).max() < START_POSE_TOLERANCE
