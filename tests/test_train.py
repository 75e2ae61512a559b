"""Training: the loss terms are wired, a step learns, runs are deterministic and resumable."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from export.checkpoint import load_checkpoint, random_checkpoint
from export.clustering import cluster_dataset
from export.train import TrainConfig, commitment_offsets, load_training_data, make_batch, sample_delays, train, training_step
from kinrt_edge.core.errors import KinRTError
from kinrt_edge.core.joints import CAMERA_NAMES
from kinrt_edge.core.manifest import read_manifest
from kinrt_edge.core.manifest_schema import validate
from kinrt_edge.core.tasks import PROMPTS
from kinrt_edge.data.archetypes import save_labels
from kinrt_edge.data.dataset import DatasetMeta, DemoDataset, DemoWriter, Episode


def write_demos(root, episodes: int = 6, long_prompt: str | None = None):
    """Short synthetic episodes (two motion types) at the tiny preset's 32 px, prompted as the DIYRobot is."""
    writer = DemoWriter(root, DatasetMeta(control_hz=20.0, image_size=32))
    rng = np.random.default_rng(0)
    for e in range(episodes):
        T = 40
        ramp = np.linspace(0, 1, T)[:, None]
        direction = np.zeros(14, np.float32)
        direction[[0, 1] if e % 2 else [7, 8]] = 0.8
        actions = (ramp * direction + rng.normal(0, 0.01, (T, 14))).astype(np.float32)
        state = np.concatenate([actions[:1], actions[:-1]])
        images = {c: rng.integers(0, 256, (T, 32, 32, 3), dtype=np.uint8) for c in CAMERA_NAMES}
        writer.add(
            Episode(
                images=images,
                state=state,
                actions=actions,
                task="pick_box" if e % 2 else "press_button",
                prompt=long_prompt or (PROMPTS["pick_box"] if e % 2 else PROMPTS["press_button"]),
                seed=e,
                success=True,
            )
        )
    return root


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = write_demos(tmp_path_factory.mktemp("demos"))
    labels, _ = cluster_dataset(DemoDataset(root), k=4, seed=0)
    save_labels(root / "labels.npz", labels)
    return root


def test_one_step_decreases_the_loss_on_a_fixed_batch(dataset):
    ckpt = random_checkpoint("tiny", seed=0)
    model = ckpt.model.train()
    data = load_training_data(dataset, dataset / "labels.npz", model.cfg, model.cfg.horizon)
    obs, actions = make_batch(data, np.arange(16))
    labels = torch.from_numpy(data.labels[:16])
    tc = TrainConfig(router_noise_std=0.0)
    optimizer = torch.optim.SGD(model.parameters(), lr=0.05)

    def loss_on_fixed_batch():
        return training_step(model, obs, actions, labels, tc, torch.Generator().manual_seed(0))[0]

    before = loss_on_fixed_batch()
    optimizer.zero_grad()
    before.backward()
    optimizer.step()
    after = loss_on_fixed_batch()
    assert after.item() < before.item()


def test_router_loss_reaches_only_the_router_and_scales_with_its_coefficient(dataset):
    model = random_checkpoint("tiny", seed=0).model.train()
    data = load_training_data(dataset, dataset / "labels.npz", model.cfg, model.cfg.horizon)
    obs, actions = make_batch(data, np.arange(8))
    labels = torch.from_numpy(data.labels[:8])

    def grads(coef):
        model.zero_grad()
        total, action_loss, router_loss, _ = training_step(
            model, obs, actions, labels, TrainConfig(router_loss_coef=coef, router_noise_std=0.0), torch.Generator().manual_seed(0)
        )
        (total - action_loss).backward()  # the router term alone
        return router_loss.item(), {n: None if p.grad is None else p.grad.clone() for n, p in model.named_parameters()}

    r1, g1 = grads(0.05)
    r2, g2 = grads(0.10)
    assert r1 > 0 and r1 == pytest.approx(r2)
    router = [n for n in g1 if n.startswith("router.")]
    assert router and all(g1[n] is not None and g1[n].abs().sum() > 0 for n in router)
    torch.testing.assert_close(g2[router[0]], 2 * g1[router[0]])
    # Stop-gradient: the supervised router loss must not shape the prefix (KinRT's pooled input is detached).
    assert all(g1[n] is None or g1[n].abs().sum() == 0 for n in g1 if n.startswith("prefix_layers."))


def test_implicit_routing_trains_the_router_through_the_action_loss(dataset):
    model = random_checkpoint("tiny", seed=0).model.train()
    data = load_training_data(dataset, None, model.cfg, model.cfg.horizon)
    obs, actions = make_batch(data, np.arange(8))
    _, action_loss, router_loss, _ = training_step(
        model, obs, actions, torch.zeros(8, dtype=torch.long), TrainConfig(routing="implicit"), torch.Generator().manual_seed(0)
    )
    action_loss.backward()
    assert router_loss.item() == 0.0
    assert model.router.net[0].weight.grad.abs().sum() > 0


def test_train_is_deterministic_and_resumable(dataset, tmp_path):
    tc = TrainConfig(preset="tiny", steps=4, batch_size=4, save_every=2, warmup=2)
    a = train(dataset, dataset / "labels.npz", tmp_path / "a.pt", tc)
    b = train(dataset, dataset / "labels.npz", tmp_path / "b.pt", tc)
    for (n, x), (_, y) in zip(a.model.state_dict().items(), b.model.state_dict().items()):
        assert torch.equal(x, y), n
    # Stop after 2 steps, resume to 4: the same weights as the uninterrupted run.
    train(dataset, dataset / "labels.npz", tmp_path / "c.pt", TrainConfig(**{**tc.__dict__, "steps": 2}))
    c = train(dataset, dataset / "labels.npz", tmp_path / "c.pt", tc, resume=True)
    for (n, x), (_, y) in zip(a.model.state_dict().items(), c.model.state_dict().items()):
        assert torch.allclose(x, y, atol=1e-6), n
    loaded = load_checkpoint(tmp_path / "a.pt")
    assert loaded.extra["step"] == 4 and loaded.config.num_experts == 4


def test_dense_baseline_has_no_router_and_exports(dataset, tmp_path):
    from export.exporter import export_bundle

    ckpt = train(dataset, None, tmp_path / "d.pt", TrainConfig(preset="tiny", routing="dense", steps=1, batch_size=2))
    assert ckpt.model.router is None and ckpt.config.num_experts == 0
    # No router accuracy to record: None in the history (JSON has no NaN, and the manifest refuses it).
    assert all(r["router_acc"] is None for r in load_checkpoint(tmp_path / "d.pt").extra["history"])
    export_bundle(tmp_path / "d.pt", tmp_path / "bundle", steps=1, parity_count=1)
    assert read_manifest(tmp_path / "bundle").config.num_experts == 0


def test_a_trained_bundle_lists_the_prompts_and_the_start_pose_it_was_trained_with(dataset, tmp_path):
    from export.exporter import export_bundle

    train(dataset, None, tmp_path / "i.pt", TrainConfig(preset="tiny", routing="implicit", steps=1, batch_size=2))
    want = {"press_button": PROMPTS["press_button"], "pick_box": PROMPTS["pick_box"]}
    extra = load_checkpoint(tmp_path / "i.pt").extra
    assert extra["task_prompts"] == want
    # where the demonstrations start: the mean of every episode's first state (run --robot approaches it first)
    first_states = np.mean([ep.state[0] for _, ep in DemoDataset(dataset).iter_episodes()], axis=0)
    assert np.abs(first_states).max() > 0 and np.allclose(extra["start_pose"], first_states, atol=1e-6)
    export_bundle(tmp_path / "i.pt", tmp_path / "bundle", steps=1, parity_count=1)
    manifest = read_manifest(tmp_path / "bundle")
    assert manifest.task_prompts == want  # what run --sim and eval will send
    assert np.allclose(manifest.start_pose, first_states, atol=1e-6)
    validate(json.loads((tmp_path / "bundle" / "manifest.json").read_text()))


def test_a_prompt_too_long_for_the_preset_is_refused_at_start(tmp_path):
    root = write_demos(tmp_path / "long", episodes=1, long_prompt="press the button " * 20)
    with pytest.raises(KinRTError, match=r"1 prompt\(s\) do not fit the preset's max_tokens 64; the longest, .* needs 83 tokens"):
        train(root, None, tmp_path / "x.pt", TrainConfig(preset="tiny", routing="dense", steps=1, batch_size=2))
    assert not (tmp_path / "x.pt").exists()


def test_training_init_starts_every_action_expert_layer_as_the_identity():
    """adaLN-Zero: all modulations start at zero, so each expert layer passes its input through unchanged."""
    from export.model import KinRTPolicy, init_for_training
    from kinrt_edge.core.config import preset

    model = KinRTPolicy(preset("tiny"))
    init_for_training(model, seed=0)
    B, H, P = 2, model.cfg.horizon, 5
    layer_mods, final_mod = model.modulations(torch.rand(B))
    # (gain, shift, gate) = (1 + 0, 0, 0) everywhere
    for mods in (layer_mods, final_mod):
        assert torch.equal(mods[..., 0, :], torch.ones_like(mods[..., 0, :])) and torch.count_nonzero(mods[..., 1:, :]) == 0
    h = torch.randn(B, H, model.cfg.expert_width)
    kv = torch.randn(B, model.cfg.num_kv_heads, P, model.cfg.head_dim)
    positions, allowed = model.suffix_geometry(torch.ones(B, P, dtype=torch.bool))
    weights = torch.nn.functional.one_hot(torch.tensor([0, 3]), model.cfg.num_experts).float()
    for i, layer in enumerate(model.expert_layers):
        out = layer(h, positions, kv, kv, allowed, layer_mods[:, i], model.moe_ffns(weights)[i])
        torch.testing.assert_close(out, h)


def test_checkpoint_holds_the_ema_of_the_weights_and_training_itself_is_unchanged(dataset, tmp_path):
    # warmup > steps: the lr of step i does not depend on the run's length, so runs of 1 and 2 steps share step 1.
    base = dict(preset="tiny", batch_size=4, warmup=10, router_noise_std=0.0)
    w1 = train(dataset, dataset / "labels.npz", tmp_path / "w1.pt", TrainConfig(**base, steps=1, ema_decay=0.0)).model.state_dict()
    w2 = train(dataset, dataset / "labels.npz", tmp_path / "w2.pt", TrainConfig(**base, steps=2, ema_decay=0.0)).model.state_dict()
    ema = train(dataset, dataset / "labels.npz", tmp_path / "e.pt", TrainConfig(**base, steps=2, ema_decay=0.25))
    raw = torch.load(tmp_path / "e.pt.state", weights_only=True)["model"]
    assert ema.extra["ema_updates"] == 2
    changed = 0
    for name, w in w2.items():
        torch.testing.assert_close(raw[name], w)  # the EMA only reads the weights
        # First update copies step 1's weights, the second blends: 0.25 * w1 + 0.75 * w2.
        torch.testing.assert_close(ema.model.state_dict()[name], 0.25 * w1[name] + 0.75 * w)
        changed += not torch.equal(w1[name], w)
    assert changed > 0


def test_rtc_training_leaves_the_committed_actions_out_of_the_loss(dataset):
    model = random_checkpoint("tiny", seed=0, rtc_max_delay=8).model.train()
    data = load_training_data(dataset, dataset / "labels.npz", model.cfg, model.cfg.horizon)
    obs, actions = make_batch(data, np.arange(4))
    gen = torch.Generator().manual_seed(1)
    noise, t = torch.randn(actions.shape, generator=gen), torch.full((4,), 0.7)
    delay = torch.tensor([0, 3, 8, 5])
    loss = lambda n, d=delay: model.loss(obs, actions, n, t, delay=d)[0].item()  # noqa: E731
    other = noise.clone()
    for b, d in enumerate(delay):  # new noise where the actions are committed: they sit clean at time 0, unscored
        other[b, :d] = torch.randn((int(d), actions.shape[-1]), generator=gen)
    assert loss(other) == pytest.approx(loss(noise), abs=1e-7)
    assert loss(other, None) != pytest.approx(loss(noise, None), abs=1e-4)  # without RTC the same noise counts


def test_rtc_delays_are_drawn_as_asked_and_an_unknown_way_is_refused(dataset, tmp_path):
    gen = torch.Generator().manual_seed(0)
    uniform, exponential, mixed = (sample_delays(6, 20_000, how, gen) for how in ("uniform", "exponential", "mixed"))
    assert uniform.min() == exponential.min() == mixed.min() == 0 and uniform.max() == exponential.max() == mixed.max() == 6
    share = lambda d, x: float((x == d).float().mean())  # noqa: E731
    assert abs(share(0, uniform) - 1 / 7) < 0.01 and abs(share(6, uniform) - 1 / 7) < 0.01
    p0 = 1 / sum(np.exp(-np.arange(7)))  # P(d) ~ e^-d: 0.58 at d = 0, a chunk's first action in the loss that often
    assert abs(share(0, exponential) - p0) < 0.01 and abs(share(1, exponential) - p0 / np.e) < 0.01
    assert abs(share(0, mixed) - 0.5) < 0.01 and abs(share(6, mixed) - 1 / 12) < 0.01
    with pytest.raises(KinRTError, match=r"--rtc-delays must be one of \('uniform', 'exponential', 'mixed'\), got 'gauss'"):
        train(dataset, dataset / "labels.npz", tmp_path / "x.pt", TrainConfig(preset="tiny", steps=1, rtc_max_delay=4, rtc_delays="gauss"))
    assert not (tmp_path / "x.pt").exists()


def test_commitment_offsets_move_the_commitments_and_fade_back_after_them():
    delay, shape = torch.tensor([0, 3, 8, 5]), (4, 10, 3)
    plain = commitment_offsets(delay, shape, 0.1, 0, torch.Generator().manual_seed(1))
    faded = commitment_offsets(delay, shape, 0.1, 4, torch.Generator().manual_seed(1))
    assert plain[0].abs().max() == 0 and faded[0].abs().max() == 0  # nothing committed, nothing moves
    for b, d in enumerate(delay.tolist()[1:], start=1):
        assert plain[b, :d].abs().min() > 0 and plain[b, d:].abs().max() == 0  # the free actions' target stays
        torch.testing.assert_close(faded[b, :d], plain[b, :d])
        # after the commitments the target fades from the last one's displacement: 4/5, 3/5, ... 0 over 4 actions
        fade = faded[b, d:] / plain[b, d - 1]
        expected = torch.tensor([4, 3, 2, 1, 0, 0, 0][: 10 - d], dtype=torch.float32)[:, None].expand_as(fade) / 5
        torch.testing.assert_close(fade, expected)
    # an offset and a drift per sample and joint: constant in time but for the drift, std about 0.1 at the start
    many = commitment_offsets(torch.full((4000,), 10), (4000, 10, 3), 0.1, 0, torch.Generator().manual_seed(2))
    assert abs(float(many[:, 0].std()) - 0.1) < 0.005 and float((many[:, 1:] - many[:, :-1]).std(dim=1).max()) < 1e-6


def test_the_training_loss_sees_the_perturbed_commitments_and_their_recovery(dataset, tmp_path):
    model = random_checkpoint("tiny", seed=0, rtc_max_delay=8).model.train()
    data = load_training_data(dataset, dataset / "labels.npz", model.cfg, model.cfg.horizon)
    obs, actions = make_batch(data, np.arange(4))
    labels = torch.from_numpy(data.labels[:4])

    def loss(**knobs):
        tc = TrainConfig(router_noise_std=0.0, rtc_max_delay=8, rtc_delays="uniform", **knobs)
        return training_step(model, obs, actions, labels, tc, torch.Generator().manual_seed(3))[1].item()

    clean, noisy, recovering = loss(), loss(rtc_prefix_noise=0.1), loss(rtc_prefix_noise=0.1, rtc_noise_recovery=5)
    assert len({clean, noisy, recovering}) == 3
    for knobs, message in [
        (dict(rtc_prefix_noise=0.1), "--rtc-prefix-noise must be >= 0 and needs --rtc-max-delay"),
        (dict(rtc_max_delay=8, rtc_noise_recovery=5), "--rtc-noise-recovery must be >= 0 and needs --rtc-prefix-noise"),
    ]:
        with pytest.raises(KinRTError, match=message):
            train(dataset, dataset / "labels.npz", tmp_path / "x.pt", TrainConfig(preset="tiny", steps=1, **knobs))
    assert not (tmp_path / "x.pt").exists()


def test_rtc_training_scores_the_velocity_that_inference_integrates(dataset):
    """No train/inference gap in the per-token time: at the same x_t, time and delay, the training loss is the masked
    error of the velocity the Euler loop integrates (and the exported graphs are parity-checked against that loop)."""
    model = random_checkpoint("tiny", seed=0, rtc_max_delay=8).model.eval()
    data = load_training_data(dataset, dataset / "labels.npz", model.cfg, model.cfg.horizon)
    obs, actions = make_batch(data, np.arange(4))
    noise, t, delay = torch.randn(actions.shape, generator=torch.Generator().manual_seed(2)), 0.7, torch.tensor([0, 3, 8, 5])
    with torch.no_grad():
        loss = model.loss(obs, actions, noise, torch.full((4,), t), delay=delay)[0].item()
        k, v, mask, routing = model.prefix(**obs)
        positions, allowed = model.suffix_geometry(mask)
        committed = model.committed(delay, 4)
        x = model.fix_committed(t * noise + (1 - t) * actions, t, noise, actions, committed, prefix_conditioned=True)
        pred = model.velocity(x, k, v, positions, allowed, model.step_modulations(t, 4, committed), model.moe_ffns(routing[2]))
    free = (~committed).float()
    want = ((pred - (noise - actions)).pow(2) * free).sum() / (free.sum() * actions.shape[-1])
    assert loss == pytest.approx(want.item(), rel=1e-5)
    # and the per-token time reaches the free actions (through attention): all tokens at time t predict otherwise
    with torch.no_grad():
        flat = model.velocity(x, k, v, positions, allowed, model.step_modulations(t, 4, None), model.moe_ffns(routing[2]))
    assert ((flat - pred).abs() * free)[1:].max() > 1e-3 and torch.equal(flat[0], pred[0])  # sample 0: nothing committed


def test_an_rtc_trained_model_exports_prefix_conditioned_graphs(dataset, tmp_path):
    from export.exporter import export_bundle

    ckpt = train(dataset, dataset / "labels.npz", tmp_path / "r.pt", TrainConfig(preset="tiny", steps=2, batch_size=2, rtc_max_delay=6))
    assert ckpt.config.rtc_max_delay == 6
    manifest = export_bundle(tmp_path / "r.pt", tmp_path / "bundle", steps=2, parity_count=3)
    assert manifest.rtc == {"method": "prefix_conditioning", "max_delay": 6}
    assert read_manifest(tmp_path / "bundle").config.rtc_max_delay == 6
    validate(json.loads((tmp_path / "bundle" / "manifest.json").read_text()))


def test_a_fine_tune_starts_from_the_checkpoint_and_may_add_rtc(dataset, tmp_path):
    """--init-from: the source's weights, a fresh schedule; lr 0 for one step leaves them exactly as they were."""
    source = train(dataset, dataset / "labels.npz", tmp_path / "s.pt", TrainConfig(preset="tiny", steps=2, batch_size=2))
    tuned = train(
        dataset,
        dataset / "labels.npz",
        tmp_path / "t.pt",
        TrainConfig(preset="tiny", steps=1, batch_size=2, lr=0.0, rtc_max_delay=6),
        init_from=tmp_path / "s.pt",
    )
    assert tuned.config.rtc_max_delay == 6 and load_checkpoint(tmp_path / "t.pt").extra["init_from"] == str(tmp_path / "s.pt")
    for (n, x), (_, y) in zip(source.model.state_dict().items(), tuned.model.state_dict().items()):
        assert torch.equal(x, y), n
    fresh = train(dataset, dataset / "labels.npz", tmp_path / "f.pt", TrainConfig(preset="tiny", steps=1, batch_size=2, lr=0.0))
    assert not torch.equal(fresh.model.action_out_proj.weight, source.model.action_out_proj.weight)


def test_a_fine_tune_from_another_architecture_is_refused_before_anything_is_written(dataset, tmp_path):
    train(dataset, None, tmp_path / "dense.pt", TrainConfig(preset="tiny", routing="dense", steps=1, batch_size=2))
    with pytest.raises(KinRTError, match=r"--init-from .*dense.pt: another model than this run's \(num_experts 0 \(this run: 4\)\)"):
        train(
            dataset,
            dataset / "labels.npz",
            tmp_path / "k.pt",
            TrainConfig(preset="tiny", steps=1, batch_size=2),
            init_from=tmp_path / "dense.pt",
        )
    assert not (tmp_path / "k.pt").exists()
