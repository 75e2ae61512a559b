"""`kinrt-edge train DATA --labels labels.npz --preset demo -o ckpt.pt`: small-scale KinRT training on CPU.

The paper's recipe at a size this machine allows:
  * flow matching, t ~ Beta(1.5, 1) * 0.999 + 0.001, target noise - a;
  * supervised router: cross-entropy against the kinematic archetype labels, coefficient 0.05, on a
    stop-gradient of the pooled prefix; exploration noise on the logits and a softmax temperature;
  * alpha-balanced sampling with replacement (alpha = 0.5: weight n_y^-alpha);
  * baselines with the same budget: ``dense`` (no routed experts) and ``implicit`` (router trained only
    through the action loss, straight-through top-1);
  * a training init with adaLN-Zero (`init_for_training`) and an EMA of the weights in the checkpoint;
  * optionally training-time real-time chunking (``rtc_max_delay``): per-token flow time, the committed
    prefix clean at time 0 and masked out of the loss.

Everything the model sees is precomputed once: frames are stored at the model's resolution by
`collect`, prompts are tokenized per frame, chunks normalized. Training is deterministic for a
seed (one thread pool size) and resumable from `<output>.state` (optimizer, sampler and RNG state).
"""

from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from export.checkpoint import KIND as CHECKPOINT_KIND
from export.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from export.model import KinRTPolicy, init_for_training
from export.sampling import BalancedSampler
from kinrt_edge.core import joints, tokenizer
from kinrt_edge.core.config import ROUTINGS, preset
from kinrt_edge.core.errors import KinRTError
from kinrt_edge.core.fsio import atomic_write
from kinrt_edge.core.outputs import check_output
from kinrt_edge.core.tasks import PROMPTS
from kinrt_edge.core.text import shorten
from kinrt_edge.core.transforms import NormStats, ObservationTransform, StateMode, relative_to_state, scale_images
from kinrt_edge.data.archetypes import load_labels
from kinrt_edge.data.dataset import DemoDataset, action_chunks
from kinrt_edge.data.dataset_sources import open_dataset
from kinrt_edge.data.lerobot_format import LeRobotKeys


@dataclass
class TrainConfig:
    preset: str = "demo"
    routing: str = "kinrt"  # kinrt (supervised router) | implicit | dense
    steps: int = 9000  # about an hour on one core of this machine (RESULTS.md)
    batch_size: int = 32
    lr: float = 1.5e-3  # 1,000-step trials (RESULTS.md): 2e-3 > 1e-3 > 5e-4; a notch lower for long runs
    warmup: int = 100
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    router_loss_coef: float = 0.05  # the paper's coefficient
    alpha: float = 0.5  # balanced sampling (0 = empirical, 1 = uniform over archetypes)
    router_noise_std: float = 1.0  # exploration noise on the router logits, training only
    router_temperature: float = 1.0
    ema_decay: float = 0.999  # the checkpoint holds an EMA of the weights (0 = the raw weights)
    seed: int = 0
    save_every: int = 500
    # training-time real-time chunking (arXiv 2512.05964): each sample's first d ~ U{0..D} actions given clean at
    # flow time 0 and left out of the loss, so at run time the committed actions can be fed the same way; 0 = off
    rtc_max_delay: int = 0
    # how d is drawn (RTC_DELAYS): uniform over 0..D; exponential, P(d) ~ e^-d (the training-time RTC code's Kinetix
    # choice); mixed, d = 0 in half the samples and uniform over 1..D in the rest. Uniform supervises action i of a chunk in only (i + 1) / (D + 1) of the samples (the first action in 1
    # of 21 at D = 20), while at a small run-time delay those first free actions are the ones executed next.
    rtc_delays: str = "uniform"
    # std (normalized action units) of an offset and a drift per sample and joint added to the committed actions (the
    # free actions' target stays the demonstration's unless rtc_noise_recovery): at run time the commitments come from the previous chunk, planned from an older
    # observation, so a model that only ever saw the demonstrator's own next actions there may trust them too much
    rtc_prefix_noise: float = 0.0
    # with rtc_prefix_noise: over how many free actions the target fades from the displaced last commitment back to the
    # demonstration (0 = the target stays the demonstration's, so the model learns to jump back at the switch)
    rtc_noise_recovery: int = 0
    # normalization statistics: "computed" from the frames, or "dataset": a LeRobot dataset's own meta/stats.json
    # (state: mean/std and, when it has them, q01/q99; actions: the absolute joints only, since delta-joint
    # statistics exist only relative to each frame's state and are always computed)
    norm_stats: str = "computed"


NORM_STATS = ("computed", "dataset")
RTC_DELAYS = ("uniform", "exponential", "mixed")


def commitment_offsets(delay: torch.Tensor, shape, std: float, recovery: int, gen: torch.Generator) -> torch.Tensor:
    """(B, H, D), added to the chunk the loss sees. On each sample's first ``delay`` actions (its commitments): per
    joint a constant offset plus a drift growing linearly to the same std at the chunk's end. After them: with
    ``recovery`` R > 0, the last commitment's displacement fading linearly to 0 over R actions (the path back to the
    demonstration that a robot displaced that way would take), else 0 (the free actions' target stays the demonstration's)."""
    B, H, D = shape
    offset, drift = (torch.randn((B, 1, D), generator=gen) * std for _ in range(2))
    displaced = offset + drift * (torch.arange(H, dtype=torch.float32) / H)[None, :, None]
    i, d = torch.arange(H)[None, :], delay.reshape(B, 1)
    last = displaced.gather(1, (d - 1).clamp(min=0)[..., None].expand(B, 1, D)) * (d > 0)[..., None]  # (B, 1, D), 0 at d = 0
    fade = (1 - (i - d + 1) / (recovery + 1)).clamp(min=0)  # R/(R+1) on the first free action, 0 from the (R+1)th on
    return torch.where((i < d)[..., None], displaced, last * fade[..., None])


def sample_delays(max_delay: int, batch: int, how: str, gen: torch.Generator) -> torch.Tensor:
    """Each sample's committed-prefix length d in 0..max_delay (training-time RTC), drawn as ``how`` says."""
    if how == "uniform":
        return torch.randint(0, max_delay + 1, (batch,), generator=gen)
    if how == "exponential":
        weights = torch.exp(-torch.arange(max_delay + 1, dtype=torch.float64))  # P(d) ~ e^-d
    else:  # mixed: every chunk's first action supervised in half the samples, every delay seen in the rest
        weights = torch.cat([torch.tensor([float(max_delay)]), torch.ones(max_delay)]).double()
    return torch.multinomial(weights, batch, replacement=True, generator=gen)


@dataclass
class TrainingData:
    """The whole dataset in memory, ready to batch: uint8 frames, tokens, normalized states and chunks, labels."""

    images: np.ndarray  # (N, C, S, S, 3) uint8
    tokens: np.ndarray  # (N, L) int64
    token_mask: np.ndarray  # (N, L) bool
    states: np.ndarray  # (N, D) float32 normalized
    chunks: np.ndarray  # (N, H, D) float32 normalized model actions (delta joints relative to the state)
    labels: np.ndarray  # (N,) int64 archetype ids
    task_index: np.ndarray  # (N,)
    transform: ObservationTransform  # the runtime's transforms, with this data's norm stats
    task_prompts: dict[str, str]  # task -> the prompt its episodes were recorded with (the checkpoint and bundle keep it)
    start_pose: np.ndarray  # (robot dim,) the mean first state of the episodes: where the robot is brought before one


def dataset_prompts(dataset: DemoDataset) -> dict[str, str]:
    """Each task's prompt, the one `run`/`eval` give the bundle: the DIYRobot's own (PROMPTS) where the task's episodes
    carry it (a dataset of its paraphrases: every one of them was trained, this is the first of them), else the one
    most of its episodes carry (ties: the first seen)."""
    counts: dict[str, Counter] = {}
    for e in dataset.episodes:
        counts.setdefault(e.task, Counter())[e.prompt] += 1
    return {task: PROMPTS[task] if PROMPTS.get(task) in c else c.most_common(1)[0][0] for task, c in counts.items()}


def check_prompts_fit(dataset: DemoDataset, data_dir: Path, cfg) -> None:
    """Refuse, before anything loads, a dataset with a prompt the model's max_tokens cannot take (template and state included)."""
    needs = {p: tokenizer.DEFAULT.length(p, cfg.prompt_state_tokens) for p in {e.prompt for e in dataset.episodes}}
    too_long = sorted((n, p) for p, n in needs.items() if n > cfg.max_tokens)
    if too_long:
        n, prompt = too_long[-1]
        raise KinRTError(
            f"{data_dir}: {len(too_long)} prompt(s) do not fit the preset's max_tokens {cfg.max_tokens}; the longest, "
            f"{shorten(prompt)!r}, needs {n} tokens with the template and state. Shorten the prompts or train a preset with more max_tokens"
        )


def _dataset_stats(computed: NormStats, given: dict[str, np.ndarray] | None, use: np.ndarray) -> NormStats:
    """``computed`` with the dataset's own figures where ``use`` is True (quantiles only where the dataset has them)."""
    if given is None:
        return computed
    fields = {k: getattr(computed, k).copy() for k in NormStats.FIELDS}
    for k in NormStats.FIELDS:
        if k in given:
            fields[k][use] = given[k][use]
    return NormStats(**fields)


def training_stats(dataset: DemoDataset, data_dir: Path, state: np.ndarray, relative: np.ndarray, delta_mask, how: str):
    """(state stats, action stats) for normalization: computed from the frames, or the dataset's own (see TrainConfig)."""
    state_stats, action_stats = NormStats.from_data(state), NormStats.from_data(relative.reshape(-1, relative.shape[-1]))
    if how == "computed":
        return state_stats, action_stats
    if how != "dataset":
        raise KinRTError(f"--norm-stats must be one of {NORM_STATS}, got {how!r}")
    if not dataset.stats:
        raise KinRTError(
            f"{data_dir} carries no statistics of its own (a LeRobot dataset's meta/stats.json); train with --norm-stats computed"
        )
    absolute = ~np.asarray(delta_mask, dtype=bool)
    use = {"state": np.ones(len(absolute), bool), "action": absolute}
    for name, given in dataset.stats.items():  # refused here, where read, not later by export's check of the checkpoint
        _check_dataset_stats(given, use[name], (dataset.stats_source or {}).get(name, f"{data_dir}: {name}"))
    return (
        _dataset_stats(state_stats, dataset.stats.get("state"), use["state"]),
        _dataset_stats(action_stats, dataset.stats.get("action"), use["action"]),
    )


def _check_dataset_stats(given: dict[str, np.ndarray], use: np.ndarray, where: str) -> None:
    """The figures training takes from the dataset (``use``: the joints it takes them for) are finite, std > 0, q99 > q01."""
    joints_of = lambda bad: np.flatnonzero(bad & use).tolist()  # noqa: E731
    for k in NormStats.FIELDS:
        if k in given and (bad := joints_of(~np.isfinite(given[k]))):
            raise KinRTError(f"{where}.{k} holds NaN/inf at joints {bad}; expected finite statistics (or train with --norm-stats computed)")
    if "std" in given and (bad := joints_of(given["std"] <= 0)):
        raise KinRTError(f"{where}.std is <= 0 at joints {bad}; expected a spread > 0 (or train with --norm-stats computed)")
    if "q01" in given and "q99" in given and (bad := joints_of(given["q99"] <= given["q01"])):
        raise KinRTError(f"{where}: q99 <= q01 at joints {bad}; expected a range to normalize by (or train with --norm-stats computed)")


def load_training_data(
    data_dir: Path, labels_path: Path | None, cfg, horizon: int, keys: LeRobotKeys | None = None, norm_stats: str = "computed"
) -> TrainingData:
    dataset = open_dataset(data_dir, keys=keys, image_size=cfg.image_size)  # a LeRobot dataset's frames are resized to the preset's
    if dataset.meta.image_size != cfg.image_size:
        raise KinRTError(
            f"{data_dir} was recorded at {dataset.meta.image_size} px but preset needs {cfg.image_size} px; "
            f"re-collect with --image-size {cfg.image_size}"
        )
    check_prompts_fit(dataset, data_dir, cfg)
    images, states, chunks, prompts, firsts = [], [], [], [], []
    for _, ep in dataset.iter_episodes():
        firsts.append(ep.state[0])
        images.append(np.stack([ep.images[c] for c in cfg.camera_names], 1))  # (T, C, S, S, 3)
        states.append(ep.state)
        chunks.append(action_chunks(ep.actions, horizon)[0])
        prompts += [ep.prompt] * ep.num_frames
    state = np.concatenate(states).astype(np.float32)
    chunk = np.concatenate(chunks).astype(np.float32)
    delta_mask = joints.DELTA_MASK if cfg.action_mode == "delta" else (False,) * cfg.action_dim
    relative = relative_to_state(chunk, state, delta_mask)
    state_stats, action_stats = training_stats(dataset, data_dir, state, relative, delta_mask, norm_stats)
    transform = ObservationTransform.for_model(cfg, tokenizer.DEFAULT, state_stats, action_stats, delta_mask)
    norm_state = transform.state_stats.normalize(state, transform.norm_mode)
    toks = [transform.prompt_tokens(p, s) for p, s in zip(prompts, norm_state)]
    table = dataset.frame_table()
    if labels_path is not None:
        labels = load_labels(labels_path)
        labels.check_matches(dataset)
        label_ids = labels.labels.astype(np.int64)
    else:
        label_ids = np.zeros(len(dataset), dtype=np.int64)
    return TrainingData(
        images=np.concatenate(images),
        tokens=np.stack([t for t, _ in toks]),
        token_mask=np.stack([m for _, m in toks]),
        states=norm_state,
        chunks=transform.model_actions(chunk, state),
        labels=label_ids,
        task_index=table["task_index"],
        transform=transform,
        task_prompts=dataset_prompts(dataset),
        start_pose=np.mean(firsts, axis=0),
    )


def make_batch(data: TrainingData, idx: np.ndarray) -> tuple[dict, torch.Tensor]:
    """A batch of prefix inputs (the runtime's, batched: every camera present) and its action targets."""
    images = torch.from_numpy(scale_images(data.images[idx]))  # (B, C, 3, S, S)
    obs = dict(
        images=images,
        image_masks=torch.ones(images.shape[:2], dtype=torch.bool),
        tokens=torch.from_numpy(data.tokens[idx]),
        token_mask=torch.from_numpy(data.token_mask[idx]),
    )
    if data.transform.state_mode is StateMode.LINEAR:
        obs["state"] = torch.from_numpy(data.states[idx])
    return obs, torch.from_numpy(data.chunks[idx])


def lr_at(step: int, tc: TrainConfig) -> float:
    if step < tc.warmup:
        return tc.lr * (step + 1) / tc.warmup
    progress = (step - tc.warmup) / max(1, tc.steps - tc.warmup)
    return tc.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0))))


def training_step(model: KinRTPolicy, obs: dict, actions: torch.Tensor, labels: torch.Tensor, tc: TrainConfig, gen: torch.Generator):
    """One loss evaluation. Returns (total, action loss, router loss, router accuracy)."""
    B = actions.shape[0]
    # t ~ Beta(1.5, 1) by inverse CDF (its CDF is t^1.5), from the run's generator so a batch's loss is reproducible.
    t = torch.rand((B,), generator=gen) ** (1.0 / 1.5) * 0.999 + 0.001
    noise = torch.randn(actions.shape, generator=gen)
    routed = model.router is not None
    router_noise = torch.randn((B, model.cfg.num_experts), generator=gen) * tc.router_noise_std if routed else None
    D = model.cfg.rtc_max_delay
    delay = sample_delays(D, B, tc.rtc_delays, gen) if D else None
    if D and tc.rtc_prefix_noise > 0:
        actions = actions + commitment_offsets(delay, actions.shape, tc.rtc_prefix_noise, tc.rtc_noise_recovery, gen)
    action_loss, routing = model.loss(
        obs, actions, noise, t, router_noise=router_noise, implicit_routing=tc.routing == "implicit", delay=delay
    )
    router_loss = torch.zeros(())
    accuracy = float("nan")
    if routed:
        logits = routing[0]
        accuracy = float((logits.argmax(-1) == labels).float().mean())
        if tc.routing == "kinrt":
            router_loss = F.cross_entropy(logits / model.cfg.router_temperature, labels)
    return action_loss + tc.router_loss_coef * router_loss, action_loss, router_loss, accuracy


# What a fine-tune may change of the checkpoint's config: the training-only knobs and the RTC delay.
FINE_TUNE_MAY_CHANGE = {"router_noise_std", "router_temperature", "rtc_max_delay"}


def start_from(model: KinRTPolicy, path: Path) -> None:
    """Copy a checkpoint's weights into ``model``, refusing one of another architecture (any config field but the
    fine-tunable ones differs)."""
    source = load_checkpoint(path)
    theirs, ours = asdict(source.model.cfg), asdict(model.cfg)
    differ = sorted(k for k in ours if k not in FINE_TUNE_MAY_CHANGE and theirs.get(k) != ours[k])
    if differ:
        shown = ", ".join(f"{k} {theirs.get(k)!r} (this run: {ours[k]!r})" for k in differ)
        raise KinRTError(f"--init-from {path}: another model than this run's ({shown}); train with its preset and routing")
    model.load_state_dict(source.model.state_dict())


def state_path_of(output: Path) -> Path:
    """Where a training run keeps what resuming it needs: beside the checkpoint, ``<output>.state``."""
    return output.with_name(output.name + ".state")


def is_checkpoint(path: Path) -> bool:
    """Whether ``path`` is a KinRT checkpoint (its kind), read without its tensors."""
    payload = _peek(path)
    return isinstance(payload, dict) and payload.get("kind") == CHECKPOINT_KIND


def is_train_state(path: Path) -> bool:
    """Whether ``path`` is the resume state `train` writes beside its checkpoint."""
    payload = _peek(path)
    return isinstance(payload, dict) and {"model", "optimizer", "sampler", "step"} <= set(payload)


def _peek(path: Path):
    try:  # mmap: the tensors stay on disk; a foreign or broken file is simply not ours
        return torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception:
        return None


def check_train_output(output: Path, force: bool, resume: bool) -> None:
    """Refuse, before the data is loaded, a checkpoint or state path holding anything but this command's own kind;
    its own kind is replaced with ``force``, or continued with ``resume`` when its state is there to continue."""
    state = state_path_of(output)
    resumable = check_output(state, "a training state (<checkpoint>.state)", is_train_state, force or resume, command="kinrt-edge train")
    check_output(output, "a KinRT checkpoint", is_checkpoint, force or (resume and resumable), command="kinrt-edge train")


def train(
    data_dir: Path,
    labels_path: Path | None,
    output: Path,
    tc: TrainConfig,
    resume: bool = False,
    progress=None,
    threads: int | None = None,
    keys: LeRobotKeys | None = None,
    init_from: Path | None = None,
) -> Checkpoint:
    """Train from the training init, or fine-tune from ``init_from``'s weights (a fresh optimizer and schedule: how
    training-time RTC is usually added to a trained policy). ``resume`` continues this run from <output>.state."""
    if threads:
        torch.set_num_threads(threads)
    if tc.routing not in ROUTINGS:
        raise KinRTError(f"--routing must be one of {ROUTINGS}, got {tc.routing!r}")
    if tc.rtc_prefix_noise < 0 or (tc.rtc_prefix_noise > 0 and not tc.rtc_max_delay):
        raise KinRTError(
            f"--rtc-prefix-noise must be >= 0 and needs --rtc-max-delay, got {tc.rtc_prefix_noise} with D = {tc.rtc_max_delay}"
        )
    if tc.rtc_noise_recovery < 0 or (tc.rtc_noise_recovery > 0 and not tc.rtc_prefix_noise):
        raise KinRTError(
            f"--rtc-noise-recovery must be >= 0 and needs --rtc-prefix-noise, got {tc.rtc_noise_recovery} with SIGMA = {tc.rtc_prefix_noise}"
        )
    if tc.rtc_delays not in RTC_DELAYS:
        raise KinRTError(f"--rtc-delays must be one of {RTC_DELAYS}, got {tc.rtc_delays!r}")
    if tc.routing == "kinrt" and labels_path is None:
        raise KinRTError("KinRT routing needs --labels labels.npz from `kinrt-edge cluster`")
    torch.manual_seed(tc.seed)
    overrides = dict(router_noise_std=tc.router_noise_std, router_temperature=tc.router_temperature, rtc_max_delay=tc.rtc_max_delay)
    if tc.routing == "dense":
        overrides["num_experts"] = 0
    cfg = preset(tc.preset, **overrides)
    data = load_training_data(data_dir, labels_path, cfg, cfg.horizon, keys=keys, norm_stats=tc.norm_stats)
    model = KinRTPolicy(cfg)
    init_for_training(model, tc.seed)
    if init_from is not None and not (resume and output.with_name(output.name + ".state").is_file()):
        start_from(model, init_from)
    model.train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    # Balanced by archetype for KinRT; the baselines see the data as it is.
    sampler = BalancedSampler(data.labels, alpha=tc.alpha if tc.routing == "kinrt" else 0.0, seed=tc.seed)
    gen = torch.Generator().manual_seed(tc.seed)
    # Flow-matching samples from the EMA weights are smoother than from the last step's (the raw
    # weights jitter with the lr); the first update copies the weights, so a resumed run needs no warmup.
    ema = AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(tc.ema_decay), use_buffers=True) if tc.ema_decay > 0 else None
    state_path = state_path_of(output)
    start, history = 0, []
    if resume and state_path.is_file():
        state = torch.load(state_path, weights_only=True)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        sampler.load_state_dict(state["sampler"])
        gen.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        start, history = state["step"], state["history"]
        if ema is not None and "ema" in state:  # a state from before EMA: the EMA starts at the resumed weights
            ema.load_state_dict(state["ema"])

    def checkpoint(step: int) -> Checkpoint:
        model.eval()
        extra = {"train": asdict(tc), "step": step, "history": history[-50:], "num_frames": int(len(data.labels))}
        extra["task_prompts"] = data.task_prompts  # the exporter copies it into the manifest: run/eval prompt with these
        extra["start_pose"] = [float(x) for x in data.start_pose]  # and this: `run --robot` approaches it first
        if init_from is not None:
            extra["init_from"] = str(init_from)
        if ema is not None:
            extra["ema_updates"] = int(ema.n_averaged)
        weights = ema.module if ema is not None and ema.n_averaged > 0 else model
        ckpt = Checkpoint(
            model=weights,
            state_stats=data.transform.state_stats,
            action_stats=data.transform.action_stats,
            delta_mask=data.transform.delta_mask,
            extra=extra,
        )
        save_checkpoint(ckpt, output)
        state = {
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "sampler": sampler.state_dict(),
            "generator": gen.get_state(),
            "torch_rng": torch.get_rng_state(),
            "step": step,
            "history": history,
        }
        if ema is not None:
            state["ema"] = ema.state_dict()
        atomic_write(state_path, lambda f: torch.save(state, f))
        model.train()
        return ckpt

    t0 = time.perf_counter()
    for step in range(start, tc.steps):
        idx = sampler.draw(tc.batch_size)
        obs, actions = make_batch(data, idx)
        for group in optimizer.param_groups:
            group["lr"] = lr_at(step, tc)
        loss, action_loss, router_loss, accuracy = training_step(model, obs, actions, torch.from_numpy(data.labels[idx]), tc, gen)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
        optimizer.step()
        if ema is not None:
            ema.update_parameters(model)
        record = {
            "step": step + 1,
            "loss": loss.item(),
            "action_loss": action_loss.item(),
            "router_loss": router_loss.item(),
            "router_acc": None if math.isnan(accuracy) else accuracy,  # no router (dense): None, as JSON allows
            "seconds": time.perf_counter() - t0,
        }
        history.append(record)
        if progress:
            progress(record)
        if (step + 1) % tc.save_every == 0:
            checkpoint(step + 1)
    return checkpoint(tc.steps)
