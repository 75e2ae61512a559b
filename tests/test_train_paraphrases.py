"""`kinrt-edge train` on a dataset of paraphrases and of approach starts: every frame is tokenized with its own
episode's prompt, the bundle is prompted with the DIYRobot's own wording, and its start pose, the mean first state,
stays where the approach settles the arms."""

import numpy as np

from export.train import dataset_prompts, load_training_data
from kinrt_edge.core.config import preset
from kinrt_edge.core.joints import CAMERA_NAMES
from kinrt_edge.core.start_tolerance import start_tolerance
from kinrt_edge.core.tasks import PARAPHRASES, PROMPTS
from kinrt_edge.core.tokenizer import BOS, DEFAULT
from kinrt_edge.data.dataset import DatasetMeta, DemoDataset, DemoWriter, Episode
from kinrt_edge.safety.robot_model import load_robot_model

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


def test_the_start_pose_of_home_and_approach_starts_is_their_mean_within_the_tolerance_of_home(tmp_path):
    home, tolerance = load_robot_model().home, start_tolerance()
    offsets = np.random.default_rng(1).uniform(-1, 1, (4, 14)) * tolerance  # as `collect --from-approach` draws them
    firsts = [home, home + offsets[0], home + offsets[1], home, home + offsets[2], home + offsets[3]]
    write(tmp_path / "d", [("pick_box", PROMPTS["pick_box"], f) for f in firsts])
    cfg = preset("tiny")
    data = load_training_data(tmp_path / "d", None, cfg, cfg.horizon)
    np.testing.assert_allclose(data.start_pose, np.mean(np.float32(firsts), axis=0), atol=1e-6)
    assert np.all(np.abs(data.start_pose - home) <= tolerance)  # the approach goes to home, give or take its tolerance
